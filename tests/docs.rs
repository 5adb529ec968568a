//! The README's first screen stays a first screen: what egossl is, the two
//! commands, the results; no commit hashes and no paragraph-long lines
//! there (the measurements with their commits live in docs/).

const FIRST_SCREEN: usize = 60;
const LONGEST_LINE: usize = 200;

/// A word that reads as a git commit: 7 to 40 hex digits with at least one digit and one letter.
fn looks_like_a_commit(word: &str) -> bool {
    (7..=40).contains(&word.len()) && word.chars().all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase()) && word.chars().any(|c| c.is_ascii_digit()) && word.chars().any(|c| c.is_ascii_alphabetic())
}

fn first_screen_problems(readme: &str) -> Vec<String> {
    let mut problems = Vec::new();
    for (i, line) in readme.lines().take(FIRST_SCREEN).enumerate() {
        if line.chars().count() > LONGEST_LINE {
            problems.push(format!("README.md:{}: {} characters (at most {LONGEST_LINE} on the first screen)", i + 1, line.chars().count()));
        }
        let words = line.split(|c: char| !c.is_ascii_alphanumeric());
        problems.extend(words.filter(|w| looks_like_a_commit(w)).map(|w| format!("README.md:{}: commit `{w}` on the first screen", i + 1)));
    }
    problems
}

#[test]
fn the_readmes_first_screen_has_no_commit_hashes_and_no_long_lines() {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let problems = first_screen_problems(&readme);
    assert!(problems.is_empty(), "{problems:#?}");
}

#[test]
fn the_check_finds_a_planted_commit_and_a_planted_long_line() {
    assert!(looks_like_a_commit("2ac75d4") && looks_like_a_commit("c6791a2b0e") && !looks_like_a_commit("1234567") && !looks_like_a_commit("defaced") && !looks_like_a_commit("2AC75D4"));
    let planted = format!("# egossl\nmeasured at commit `2ac75d4`\n{}\n", "x".repeat(LONGEST_LINE + 1));
    let problems = first_screen_problems(&planted);
    assert_eq!(problems.len(), 2, "{problems:?}");
    assert!(problems[0].contains("README.md:2") && problems[1].contains("README.md:3"), "{problems:?}");
    let below = format!("{}measured at commit `2ac75d4`\n", "line\n".repeat(FIRST_SCREEN));
    assert!(first_screen_problems(&below).is_empty());
}

/// docs/RESULTS.md is what `egossl results docs/results --out docs/RESULTS.md` writes from the committed
/// results files, and the README's results table is its overview: no number there can drift from its run.
#[test]
fn the_results_page_and_the_readmes_table_are_the_results_files() {
    use egossl::eval::report;
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let files = report::results_files(&[repo.join("docs/results")]).unwrap();
    let studies: Vec<(String, report::Saved)> = files.iter().map(|f| (report::study_name(f), report::load(f).unwrap())).collect();
    let page = report::results_page(&studies, &report::results_command(&["docs/results".into()], std::path::Path::new("docs/RESULTS.md")));
    let written = std::fs::read_to_string(repo.join("docs/RESULTS.md")).unwrap();
    assert!(written == page, "docs/RESULTS.md is not what the results files say: regenerate it with `./egossl results docs/results --out docs/RESULTS.md`:\n{page}");
    let readme = std::fs::read_to_string(repo.join("README.md")).unwrap();
    assert!(readme.contains(&report::results_overview(&studies)), "README.md's results table is not docs/RESULTS.md's overview:\n{}", report::results_overview(&studies));
}

#[test]
fn a_results_file_is_named_after_its_study() {
    use egossl::eval::report::study_name;
    assert_eq!(study_name(std::path::Path::new("studies/study_demo/eval/results.json")), "study_demo");
    assert_eq!(study_name(std::path::Path::new("docs/results/study_demo_tasks.json")), "study_demo_tasks");
    assert_eq!(study_name(std::path::Path::new("eval/results.json")), "results");
}
