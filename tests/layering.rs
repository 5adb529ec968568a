//! The layering of docs/ARCHITECTURE.md, held by a test: every `crate::`
//! path in src/ (and `super::`, child-module and, in main.rs, `egossl::`
//! paths) is an arrow from one file to another; an arrow to a module that is
//! not on a lower layer fails, naming file and line, and so does any circle
//! of files (a folder's `mod.rs` using its own files is containment, not an
//! arrow: the files of a wing may use the types its `mod.rs` declares). The layer list and its exemptions are read from the doc's
//! "Layering" section, so the doc is the one place the order is declared.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// What the doc declares: layers from the top down, each a set of top-level
/// modules, and files exempt from the order (test-only code the doc names).
#[derive(Debug)]
struct Layers {
    order: Vec<BTreeSet<String>>,
    exempt: BTreeSet<String>,
}

impl Layers {
    /// The fenced block after `## Layering`: one layer per line, modules
    /// separated by commas, then two spaces and a description. Lines starting
    /// `Exempt` name files (`src/...rs` in backticks) outside the order.
    fn from_doc(doc: &str) -> Result<Self, String> {
        let section = doc.split("\n## Layering").nth(1).ok_or("no `## Layering` section")?;
        let section = section.split("\n## ").next().unwrap_or_default();
        let block = section.split("```").nth(1).ok_or("no fenced layer list in the Layering section")?;
        let order: Vec<BTreeSet<String>> = block
            .lines()
            .map(str::trim_end)
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split("  ").next().unwrap_or_default().split(',').map(|m| m.trim().to_owned()).filter(|m| !m.is_empty()).collect())
            .collect();
        if order.is_empty() {
            return Err("the layer list is empty".into());
        }
        let exempt = section
            .lines()
            .filter(|l| l.trim_start().starts_with("Exempt"))
            .flat_map(|l| l.split('`').skip(1).step_by(2).filter(|p| p.starts_with("src/")).map(str::to_owned).collect::<Vec<_>>())
            .collect();
        Ok(Self { order, exempt })
    }

    fn layer_of(&self, module: &str) -> Option<usize> {
        self.order.iter().position(|layer| layer.contains(module))
    }
}

/// One arrow: `file` at `line` names module `to` (a file's module path).
#[derive(Debug)]
struct Arrow {
    file: String,
    line: usize,
    from: String,
    to: String,
}

/// The module path of a source file: `src/eval/report.rs` -> `eval::report`,
/// `src/eval/mod.rs` -> `eval`.
fn module_of(rel: &Path) -> String {
    let mut parts: Vec<String> = rel.with_extension("").iter().map(|p| p.to_string_lossy().into_owned()).collect();
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    parts.join("::")
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).expect("read src").flatten().map(|e| e.path()).collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// A line without its `//` comment (doc comments included) — good enough
/// for source whose strings hold no `crate::` paths.
fn code_of(line: &str) -> &str {
    line.find("//").map_or(line, |i| &line[..i])
}

/// The `::`-separated identifiers after byte `start` of `code`.
fn path_after(code: &str, start: usize) -> Vec<String> {
    let mut segments = Vec::new();
    let mut rest = &code[start..];
    loop {
        let end = rest.find(|c: char| !(c.is_ascii_alphanumeric() || c == '_')).unwrap_or(rest.len());
        if end == 0 {
            break;
        }
        segments.push(rest[..end].to_owned());
        match rest[end..].strip_prefix("::") {
            Some(next) => rest = next,
            None => break,
        }
    }
    segments
}

/// Starts of `word` in `code` that are not the tail of a longer identifier or path.
fn starts_of<'a>(code: &'a str, word: &'a str) -> impl Iterator<Item = usize> + 'a {
    code.match_indices(word).map(|(i, _)| i).filter(move |&i| {
        let before = &code[..i];
        !(before.ends_with(|c: char| c.is_ascii_alphanumeric() || c == '_') || before.ends_with("::"))
    })
}

/// Every arrow of the source tree under `src`.
fn arrows(src: &Path) -> (BTreeSet<String>, Vec<Arrow>) {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let rel_of = |p: &Path| p.strip_prefix(src).expect("under src").to_owned();
    let modules: BTreeSet<String> = files.iter().map(|f| module_of(&rel_of(f))).collect();
    // The longest prefix of `path` that is a module with a file of its own.
    let resolve = |path: &[String]| (1..=path.len()).rev().map(|n| path[..n].join("::")).find(|m| modules.contains(m));
    let mut out = Vec::new();
    for file in &files {
        let rel = rel_of(file);
        let from = module_of(&rel);
        let name = format!("src/{}", rel.display());
        let text = std::fs::read_to_string(file).expect("read source");
        let parent: Vec<String> = from.split("::").map(str::to_owned).collect::<Vec<_>>()[..from.split("::").count() - 1].to_vec();
        let children: Vec<String> = text
            .lines()
            .filter_map(|l| code_of(l).trim().strip_prefix("pub mod ").or_else(|| code_of(l).trim().strip_prefix("mod ")))
            .filter_map(|l| l.strip_suffix(';').map(str::to_owned))
            .collect();
        for (index, line) in text.lines().enumerate() {
            let code = code_of(line);
            let mut named: Vec<Vec<String>> = Vec::new();
            let root = if from == "main" { "egossl::" } else { "crate::" };
            named.extend(starts_of(code, root).map(|i| path_after(code, i + root.len())));
            named.extend(starts_of(code, "super::").map(|i| parent.iter().cloned().chain(path_after(code, i + "super::".len())).collect()));
            for child in &children {
                let own = format!("{child}::");
                let here: Vec<String> = if from == "main" || from == "lib" { vec![] } else { from.split("::").map(str::to_owned).collect() };
                named.extend(starts_of(code, &own).chain(starts_of(code, &format!("self::{own}")).map(|i| i + "self::".len())).map(|i| here.iter().cloned().chain(path_after(code, i)).collect()));
            }
            for path in named {
                if let Some(to) = resolve(&path).filter(|to| *to != from) {
                    out.push(Arrow { file: name.clone(), line: index + 1, from: from.clone(), to });
                }
            }
        }
    }
    (modules, out)
}

fn top(module: &str) -> &str {
    module.split("::").next().unwrap_or(module)
}

/// Circles of files (strongly connected components with more than one
/// file), each as the sorted list of its modules.
fn circles(edges: &BTreeMap<String, BTreeSet<String>>) -> Vec<Vec<String>> {
    // Kosaraju: finish order on the graph, then components on its reverse.
    let nodes: BTreeSet<&String> = edges.keys().chain(edges.values().flatten()).collect();
    let mut seen = BTreeSet::new();
    let mut finished = Vec::new();
    for &start in &nodes {
        if !seen.insert(start.clone()) {
            continue;
        }
        let mut stack: Vec<(&String, Vec<&String>)> = vec![(start, edges.get(start).map(|s| s.iter().collect()).unwrap_or_default())];
        while let Some((node, pending)) = stack.last_mut() {
            match pending.pop() {
                Some(next) if seen.insert(next.clone()) => {
                    let next_edges = edges.get(next).map(|s| s.iter().collect()).unwrap_or_default();
                    stack.push((next, next_edges));
                }
                Some(_) => {}
                None => {
                    finished.push((*node).clone());
                    stack.pop();
                }
            }
        }
    }
    let mut reverse: BTreeMap<&String, Vec<&String>> = BTreeMap::new();
    for (from, tos) in edges {
        tos.iter().for_each(|to| reverse.entry(to).or_default().push(from));
    }
    let mut assigned = BTreeSet::new();
    let mut out = Vec::new();
    for node in finished.iter().rev() {
        if !assigned.insert(node.clone()) {
            continue;
        }
        let (mut component, mut stack) = (vec![node.clone()], vec![node]);
        while let Some(n) = stack.pop() {
            for &prev in reverse.get(n).into_iter().flatten() {
                if assigned.insert(prev.clone()) {
                    component.push(prev.clone());
                    stack.push(prev);
                }
            }
        }
        if component.len() > 1 {
            component.sort();
            out.push(component);
        }
    }
    out
}

/// Everything wrong with the tree under `src` against the doc's layers.
fn problems(src: &Path, doc: &str) -> Vec<String> {
    let layers = match Layers::from_doc(doc) {
        Ok(l) => l,
        Err(e) => return vec![format!("docs/ARCHITECTURE.md: {e}")],
    };
    let (modules, arrows) = arrows(src);
    let mut out = Vec::new();
    for module in modules.iter().map(|m| top(m)).collect::<BTreeSet<_>>() {
        if module != "lib" && layers.layer_of(module).is_none() {
            out.push(format!("module `{module}` is on no layer of docs/ARCHITECTURE.md"));
        }
    }
    let mut edges: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for a in arrows.iter().filter(|a| !layers.exempt.contains(&a.file)) {
        // A folder's mod.rs composes its own files: that is containment, not an arrow of a circle.
        if !a.to.starts_with(&format!("{}::", a.from)) {
            edges.entry(a.from.clone()).or_default().insert(a.to.clone());
        }
        let (from, to) = (top(&a.from), top(&a.to));
        if from == to {
            continue;
        }
        if let (Some(lf), Some(lt)) = (layers.layer_of(from), layers.layer_of(to)) {
            if lt <= lf {
                let how = if lt == lf { "is on the same layer as" } else { "is above" };
                out.push(format!("{}:{}: `{from}` imports `{}`, which {how} `{from}`", a.file, a.line, a.to));
            }
        }
    }
    let mut wings: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for a in arrows.iter().filter(|a| !layers.exempt.contains(&a.file) && top(&a.from) != top(&a.to)) {
        wings.entry(top(&a.from).to_owned()).or_default().insert(top(&a.to).to_owned());
    }
    for circle in circles(&wings) {
        out.push(format!("import circle between wings: {}", circle.join(" -> ")));
    }
    for circle in circles(&edges) {
        out.push(format!("import circle: {}", circle.join(" -> ")));
    }
    out
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn the_source_tree_keeps_the_documented_layers() {
    let doc = std::fs::read_to_string(repo().join("docs/ARCHITECTURE.md")).unwrap();
    let found = problems(&repo().join("src"), &doc);
    assert!(found.is_empty(), "{} layering problems:\n{}", found.len(), found.join("\n"));
}

#[test]
fn every_module_is_in_the_architecture_table() {
    let doc = std::fs::read_to_string(repo().join("docs/ARCHITECTURE.md")).unwrap();
    let mut files = Vec::new();
    rust_files(&repo().join("src"), &mut files);
    let missing: Vec<String> = files
        .iter()
        .map(|f| format!("src/{}", f.strip_prefix(repo().join("src")).unwrap().display()))
        .filter(|f| f != "src/lib.rs")
        .filter(|f| {
            // A file is in the table by its path, or by its name in its folder's row.
            let (folder, name) = f.rsplit_once('/').unwrap();
            let folder_row = doc.lines().find(|l| l.starts_with(&format!("| `{folder}/`")));
            !doc.contains(&format!("`{f}`")) && !folder_row.is_some_and(|row| row.contains(&format!("`{name}`")))
        })
        .collect();
    assert!(missing.is_empty(), "files docs/ARCHITECTURE.md's module table does not name: {missing:?}");
}

/// A tree made here: `low` below `high`, one upward import and one circle.
fn write_tree(dir: &Path, files: &[(&str, &str)]) {
    for (path, text) in files {
        let path = dir.join(path);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }
}

const DOC: &str = "# A\n\n## Layering\ntext\n\n```\nmain  the CLI\nhigh, side  the top\nlow  the bottom\n```\n\nExempt from the order: `src/low/test_only.rs`.\n\n## Next\n";

#[test]
fn an_upward_import_is_named_with_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    write_tree(
        dir.path(),
        &[
            ("main.rs", "use egossl::high::run;\n"),
            ("high/mod.rs", "pub mod part;\nuse crate::low::x;\n"),
            ("high/part.rs", "// crate::main in a comment is no arrow\nfn f() { super::g(); }\n"),
            ("side.rs", "fn f() {}\n"),
            ("low/mod.rs", "pub mod test_only;\nfn f() {\n    let _ = crate::high::part::y();\n}\n"),
            ("low/test_only.rs", "use crate::high;\n"),
        ],
    );
    let found = problems(dir.path(), DOC);
    assert_eq!(found.len(), 3, "{found:?}");
    assert_eq!(found[0], "src/low/mod.rs:3: `low` imports `high::part`, which is above `low`");
    assert_eq!(found[1], "import circle between wings: high -> low");
    assert!(found[2].starts_with("import circle: high -> high::part -> low"), "{found:?}");
}

#[test]
fn same_layer_imports_circles_and_unlisted_modules_fail() {
    let dir = tempfile::tempdir().unwrap();
    write_tree(
        dir.path(),
        &[
            ("high/mod.rs", "mod a;\nmod b;\nfn f() { a::x(); }\n"),
            ("high/a.rs", "use super::b::y;\n"),
            ("high/b.rs", "use crate::high::a::z;\nuse crate::side::w;\n"),
            ("side.rs", "\n"),
            ("low/mod.rs", "\n"),
            ("stray.rs", "use crate::low;\n"),
        ],
    );
    let found = problems(dir.path(), DOC);
    assert!(found.contains(&"module `stray` is on no layer of docs/ARCHITECTURE.md".to_owned()), "{found:?}");
    assert!(found.contains(&"src/high/b.rs:2: `high` imports `side`, which is on the same layer as `high`".to_owned()), "{found:?}");
    assert!(found.contains(&"import circle: high::a -> high::b".to_owned()), "{found:?}");
    assert_eq!(found.len(), 3, "{found:?}");
}

#[test]
fn the_layer_list_is_read_from_the_doc() {
    let layers = Layers::from_doc(DOC).unwrap();
    assert_eq!(layers.order.len(), 3);
    assert_eq!(layers.layer_of("side"), Some(1));
    assert_eq!(layers.layer_of("low"), Some(2));
    assert_eq!(layers.exempt.iter().collect::<Vec<_>>(), ["src/low/test_only.rs"]);
    assert!(Layers::from_doc("# no section\n").is_err());
}
