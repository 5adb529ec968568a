//! `egossl study`: a tiny study end to end (DINO and MAE pretrained a few
//! steps, a random-init ViT, one seed, two shifts, the viewpoint shift and
//! head masking), killed in the middle of eval and restarted, ends with the
//! results of an uninterrupted one; bad study files name the field and line.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use egossl::eval::report;
use egossl::study::Study;

/// Recipe overrides that make the demo recipes a few steps at 32 px.
const TINY: &str = r#""run.max_steps=3", "run.epochs=100", "data.batch_size=4", "data.workers=1", "model.img_size=32", "checkpoint.every_steps=2", "log.images_every_steps=0""#;
const TINY_DINO: &str = r#""objective.global_size=32", "objective.local_size=16", "objective.local_crops=2", "objective.out_dim=64", "objective.hidden_dim=64", "objective.bottleneck_dim=32""#;

fn study_file(dir: &Path, manifest: &Path) -> PathBuf {
    let text = format!(
        r#"[study]
name = "tiny"
out = "{out}"
device = "cpu"

[data]
manifest = "{manifest}"

[[encoder]]
name = "dino"
recipe = "recipes/demo_dino.toml"
set = [{TINY}, {TINY_DINO}]
head_masking = true

[[encoder]]
name = "mae"
recipe = "recipes/demo_mae.toml"
set = [{TINY}]
seeds = [0, 1]

[[encoder]]
name = "random_vit"
random_like = "dino"

[[encoder]]
name = "blind"
control = "blind"

[eval]
protocol = "quick"
demo_counts = [1]
val_demos = 1
bc_steps = 20
eval_every = 10
val_episodes = 1
episodes = 1
shift_episodes = 1
image_size = 64
shifts = ["none", "wood"]
viewpoint_views = ["front"]
"#,
        out = dir.join("study").display(),
        manifest = manifest.display(),
    );
    let file = dir.join("tiny.toml");
    std::fs::write(&file, text).unwrap();
    file
}

fn run_study(file: &Path) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_egossl")).arg("study").arg(file).output().unwrap();
    assert!(out.status.success(), "study failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

/// Waits until no process holds the folder's lock. A SIGKILLed supervisor
/// takes its worker with it, but the kernel ends that worker a moment after
/// the supervisor: a study restarted within that moment is refused, rightly,
/// as a second writer. A user restarting a killed study finds it ended.
fn wait_until_unowned(dir: &Path) {
    let lock = std::fs::File::open(dir.join(egossl::util::LOCK_FILE)).unwrap();
    let started = Instant::now();
    while lock.try_lock().is_err() {
        assert!(started.elapsed() < Duration::from_secs(60), "the killed study's worker still owns {} after a minute", dir.display());
        std::thread::sleep(Duration::from_millis(20));
    }
    lock.unlock().unwrap();
}

/// results.json without its provenance (the command differs between runs): the protocol and every episode, as text.
fn episodes_of(path: &Path) -> String {
    let mut json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    json.as_object_mut().unwrap().remove("provenance");
    serde_json::to_string_pretty(&json).unwrap()
}

fn cells(study: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(study.join("eval").join("cells")).map(|d| d.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "json")).collect()).unwrap_or_default();
    files.sort();
    files
}

#[test]
fn a_study_killed_during_eval_and_restarted_ends_like_an_uninterrupted_one() {
    let data = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(data.path());

    // Uninterrupted.
    let straight = tempfile::tempdir().unwrap();
    run_study(&study_file(straight.path(), &manifest));
    let straight_results = episodes_of(&straight.path().join("study/eval/results.json"));

    // Killed as soon as the first eval cell is written, then restarted.
    let killed = tempfile::tempdir().unwrap();
    let file = study_file(killed.path(), &manifest);
    let study = killed.path().join("study");
    let mut child = Command::new(env!("CARGO_BIN_EXE_egossl")).arg("study").arg(&file).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let started = Instant::now();
    while cells(&study).is_empty() {
        assert!(child.try_wait().unwrap().is_none(), "the study ended before its first cell was seen");
        assert!(started.elapsed() < Duration::from_secs(600), "no eval cell after 10 minutes");
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    wait_until_unowned(&study);
    let done_before = cells(&study);
    assert!(!study.join("eval/results.json").exists(), "killed after the eval finished: the test proves nothing");
    assert!(done_before.len() < 5, "all {} cells were done before the kill", done_before.len());
    let first = done_before[0].clone();
    let (bytes, mtime) = (std::fs::read(&first).unwrap(), std::fs::metadata(&first).unwrap().modified().unwrap());

    let out = run_study(&file);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("dino: final checkpoint present, not retraining"), "{stdout}");
    assert_eq!(std::fs::metadata(&first).unwrap().modified().unwrap(), mtime, "a finished cell was recomputed");
    assert_eq!(std::fs::read(&first).unwrap(), bytes);
    let restarted_results = episodes_of(&study.join("eval/results.json"));
    assert_eq!(restarted_results, straight_results, "restarted study differs from the uninterrupted one");

    // The eval stage alone, as a job on a machine without the training data: every cell is reused.
    let moved = manifest.with_extension("moved");
    std::fs::rename(&manifest, &moved).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["study", file.to_str().unwrap(), "--only", "eval"]).output().unwrap();
    std::fs::rename(&moved, &manifest).unwrap();
    assert!(out.status.success(), "eval-only study without the data failed: {}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(episodes_of(&study.join("eval/results.json")), straight_results);
    // results.json says where it came from: this checkout's commit and the command.
    let saved = report::load(&study.join("eval/results.json")).unwrap();
    let provenance = saved.provenance.expect("results.json records its provenance");
    assert!(provenance.commit.len() >= 12 && provenance.command.contains("--only eval"), "{provenance:?}");

    // What the results hold, and the report drawn from them.
    let (p, results) = report::load_results(&study.join("eval/results.json")).unwrap();
    let encoders: Vec<&str> = results.iter().map(|r| r.encoder.as_str()).collect();
    for name in ["dino", "mae", "random_vit", "blind"] {
        assert!(encoders.contains(&name), "{name} missing from {encoders:?}");
    }
    for variant in ["dino_fixture_head", "dino_segmenting_head", "dino_random_head"] {
        assert!(encoders.iter().any(|e| e.starts_with(variant)), "{variant} missing from {encoders:?}");
    }
    // 8 representations (mae twice: two pretraining runs in one row) x (2 shifts + 1 other view),
    // each with evaluations at BC steps 10 and 20, one test episode each.
    assert_eq!(results.len(), 8 * 3);
    let mut mae_runs: Vec<Option<u64>> = results.iter().filter(|r| r.encoder == "mae").map(|r| r.pretrain_seed).collect();
    mae_runs.dedup();
    assert_eq!(mae_runs, [Some(0), Some(1)]);
    assert!(results.iter().all(|r| r.evaluations.iter().map(|e| e.step).collect::<Vec<_>>() == [10, 20]));
    assert!(results.iter().all(|r| r.episodes.len() == 1 && [10, 20].contains(&r.chosen_step)));
    assert_eq!(results.iter().filter(|r| r.eval_view == Some(egossl::eval::kitchen::View::Front)).count(), 8);
    // The checkpoint is chosen on validation: the test start seeds are never among the validation ones.
    let test_stream = |s: u64| s >> 56 == egossl::eval::protocol::Purpose::Test as u64;
    assert!(results.iter().all(|r| r.episodes.iter().all(|e| test_stream(e.start))));
    // Each cell logged its BC loss and validation numbers.
    let log = std::fs::read_to_string(study.join("eval/logs/blind__seed0__demos1__left/log.jsonl")).unwrap();
    assert!(log.contains("bc/loss") && log.contains("val/success") && log.contains("val/action_error"), "{log}");
    let md = std::fs::read_to_string(study.join("report.md")).unwrap();
    assert!(md.contains(&report::markdown_table(&report::figure2(&results, &p.shifts))), "report.md lacks the Figure-2 table of results.json:\n{md}");
    assert!(md.contains(&report::markdown_table(&report::figure3(&results, &p.shifts))));
    assert!(md.contains(&report::markdown_table(&report::viewpoint(&results))));
    // The segmentation scores of the ViT rows (dino, mae, random_vit, the masked variants) beside their success.
    assert!(md.contains("## Segmentation score vs out-of-domain success") && md.contains("| random_vit | ") && md.contains("Which ranking keeps the better head"), "{md}");
    // The results page `egossl results` draws: each row's counts are the episodes results.json holds.
    let page_file = killed.path().join("results.md");
    let out = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["results", study.join("eval/results.json").to_str().unwrap(), "--out", page_file.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let page = std::fs::read_to_string(&page_file).unwrap();
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(study.join("eval/results.json")).unwrap()).unwrap();
    for row in ["dino", "mae", "random_vit", "blind"] {
        let count = |shifted: bool| {
            let runs = json["runs"].as_array().unwrap().iter().filter(|r| r["encoder"] == row && r.get("eval_view").is_none() && (r["shift"] != "none") == shifted);
            let episodes: Vec<&serde_json::Value> = runs.flat_map(|r| r["episodes"].as_array().unwrap().iter()).collect();
            (episodes.iter().filter(|e| e["success"] == true).count(), episodes.len())
        };
        let ((k, n), (k_shift, n_shift)) = (count(false), count(true));
        let line = page.lines().find(|l| l.starts_with(&format!("| {row} | "))).unwrap_or_else(|| panic!("no row {row}:\n{page}"));
        assert!(n > 0 && line.contains(&format!("; {k}/{n}) | ")) && line.ends_with(&format!("; {k_shift}/{n_shift}) |")), "{line}");
    }
    // The tiny study has no `state` control, so its instrument check fails, and mae's row pools two runs.
    assert!(page.contains("| `study` | quick | `sdoor_open` | 2 | 1 / 1 | failed (`sdoor_open`: "), "{page}");
    let scored: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(study.join("segscore.json")).unwrap()).unwrap();
    let rows: Vec<&str> = scored.iter().map(|s| s["row"].as_str().unwrap()).collect();
    assert!(rows.contains(&"mae") && rows.contains(&"dino") && !rows.contains(&"blind"), "{rows:?}");
    for png in ["figure2.png", "figure3.png", "viewpoint.png", "segscore.png"] {
        let img = image::open(study.join(png)).unwrap();
        assert!(img.width() > 200, "{png}");
    }
    // Pretraining went to the study folder, with the study's data.
    // Each pretraining run of `mae` has its folder and its seed.
    for seed in [0, 1] {
        let recipe = egossl::config::Recipe::load_saved(&study.join(format!("runs/mae-pre{seed}/recipe.toml")), &[]).unwrap();
        assert_eq!((recipe.run.seed, recipe.data.manifest.as_path()), (seed, manifest.as_path()));
    }
    assert!(md.contains("## Between pretraining runs") && md.contains("| mae | run 1 |"), "{md}");
}

#[test]
fn a_bad_study_file_names_the_field_and_line() {
    let err = |text: &str| Study::parse(Path::new("s.toml"), text).err().expect("should fail").to_string();
    let head = "[study]\nname = \"s\"\n\n[data]\nmanifest = \"m.jsonl\"\n\n";
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[[encoder]]\nname = \"b\"\nrecipe = \"r.toml\"\npath = \"x\"\n\n[eval]\n"));
    assert!(e.contains("s.toml:12") && e.contains("encoder[1].name") && e.contains("exactly one"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrandom_like = \"nobody\"\n\n[eval]\n"));
    assert!(e.contains("s.toml:9") && e.contains("encoder[0].random_like") && e.contains("nobody"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\nprotocol = \"quick\"\nbc_stepz = 10\n"));
    assert!(e.contains("s.toml:13") && e.contains("eval.bc_stepz") && e.contains("not a protocol field"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\nepisodes = \"four\"\n"));
    assert!(e.contains("s.toml:12") && e.contains("eval.episodes"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\nset = [\"run.name=b\"]\n\n[eval]\n"));
    assert!(e.contains("s.toml:10") && e.contains("encoder[0].set") && e.contains("run folder"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipy = \"r.toml\"\n\n[eval]\n"));
    assert!(e.contains("s.toml:9") && e.contains("recipy"), "{e}");
    let e = err("[study]\nname = \"../../x\"\n\n[data]\nmanifest = \"m.jsonl\"\n\n[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\n");
    assert!(e.contains("s.toml:2") && e.contains("study.name"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"floor\"\ncontrol = \"blind\"\n\n[eval]\n"));
    assert!(e.contains("s.toml:8") && e.contains("encoder[0].name") && e.contains("named after it"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\ntasks = [\"sdoor_open\", \"sdoor\"]\n"));
    assert!(e.contains("s.toml:12") && e.contains("eval.tasks") && e.contains("sdoor") && e.contains("micro_open"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\nshifts = [\"none\", \"crowded\"]\n"));
    assert!(e.contains("s.toml:12") && e.contains("eval.shifts") && e.contains("cracker_box"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\ncontrol = \"oracle\"\n\n[eval]\n"));
    assert!(e.contains("unknown control `oracle`"), "{e}");
    for (field, value) in [("image_size", "0"), ("batch_size", "-5"), ("horizon", "99999999"), ("episodes", "0"), ("shift_episodes", "0")] {
        let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\n{field} = {value}\n"));
        assert!(e.contains(&format!("eval.{field}")), "{field} = {value}: {e}");
    }
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\npath = \"x\"\nseeds = [0, 1]\n\n[eval]\n"));
    assert!(e.contains("s.toml:10") && e.contains("encoder[0].seeds") && e.contains("`recipe` encoders"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\nseeds = [1, 1]\n\n[eval]\n"));
    assert!(e.contains("s.toml:10") && e.contains("each seed once"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\nseeds = []\n\n[eval]\n"));
    assert!(e.contains("at least one seed"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\nset = [\"run.seed=3\"]\nseeds = [0]\n\n[eval]\n"));
    assert!(e.contains("encoder[0].seeds") && e.contains("run.seed"), "{e}");
    // A list holding a value twice would run its cells twice and report one episode as two; the error names field, value and line.
    for (field, value, repeated) in [("tasks", "[\"sdoor_open\", \"micro_open\", \"sdoor_open\"]", "sdoor_open"), ("shifts", "[\"none\", \"darker\", \"darker\"]", "darker"), ("demo_counts", "[5, 5]", "5"), ("seeds", "[0, 1, 0]", "0"), ("viewpoint_views", "[\"front\", \"front\"]", "front")] {
        let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\n{field} = {value}\n"));
        assert!(e.contains("s.toml:12") && e.contains(&format!("eval.{field}")) && e.contains(&format!("`{repeated}` is listed twice")), "{field} = {value}: {e}");
    }
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\nviewpoint_views = [\"left\"]\n"));
    assert!(e.contains("s.toml:12") && e.contains("eval.viewpoint_views") && e.contains("also a training view"), "{e}");
    let e = err(&format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\nseeds = [16777216]\n"));
    assert!(e.contains("eval.seeds") && e.contains("below"), "{e}");
    let seeded = Study::parse(Path::new("s.toml"), &format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\nseeds = [2, 0]\n\n[eval]\n")).unwrap();
    let runs: Vec<(Option<u64>, String)> = seeded.spec.encoders[0].runs().into_iter().map(|r| (r.seed, r.folder)).collect();
    assert_eq!(runs, [(Some(2), "a-pre2".to_owned()), (Some(0), "a-pre0".to_owned())]);
    let ok = Study::parse(Path::new("s.toml"), &format!("{head}[[encoder]]\nname = \"a\"\nrecipe = \"r.toml\"\n\n[eval]\nprotocol = \"r3m\"\nepisodes = 7\n")).unwrap();
    assert_eq!((ok.protocol.episodes, ok.protocol.bc_steps, ok.protocol.name.as_str()), (7, 20000, "r3m"));
    assert_eq!(ok.dir, Path::new("studies/s"));
}

#[test]
fn the_shipped_studies_parse_and_the_demo_study_is_sized_to_answer() {
    for file in ["recipes/study_demo.toml", "recipes/study_ego4d.toml", "recipes/study_demo_tasks.toml", "recipes/study_demo_tasks_short.toml"] {
        let study = Study::load(Path::new(file)).unwrap_or_else(|e| panic!("{file}: {e}"));
        let names: Vec<&str> = study.spec.encoders.iter().map(|e| e.name.as_str()).collect();
        for control in ["state", "blind", "pixels", "privileged"] {
            assert!(names.contains(&control), "{file} lacks the `{control}` control: {names:?}");
        }
    }
    let demo = Study::load(Path::new("recipes/study_demo.toml")).unwrap();
    let p = &demo.protocol;
    assert!(p.episodes >= 50 && p.shift_episodes >= 20 && p.shifts.len() == 8, "{p:?}");
    let tasks = Study::load(Path::new("recipes/study_demo_tasks.toml")).unwrap();
    assert_eq!((tasks.protocol.tasks.len(), tasks.protocol.shifts.len()), (4, 11), "four tasks, none + the seed paper's ten shifts");
    let short = Study::load(Path::new("recipes/study_demo_tasks_short.toml")).unwrap();
    assert_eq!(short.protocol.shifts, tasks.protocol.shifts, "the short study keeps the ten shifts");
    assert!(short.protocol.tasks.len() == 3 && short.protocol.tasks.iter().all(|t| tasks.protocol.tasks.contains(t)), "{:?}", short.protocol.tasks);
    assert!(short.protocol.episodes >= 50 && short.protocol.shift_episodes * 10 >= 100, "{:?}", short.protocol);
    let cost = Study::load(Path::new("benches/cell_cost.toml")).unwrap();
    assert_eq!((cost.spec.encoders.len(), cost.protocol.tasks.len(), cost.protocol.seeds.len(), cost.protocol.demo_counts.len(), cost.protocol.views.len()), (1, 1, 1, 1, 1), "the cost bench is one cell");
    // Every pretrained objective, and the random-init row set against them, has at least 3 runs.
    for enc in demo.spec.encoders.iter().filter(|e| e.is_seeded_kind()) {
        assert!(enc.runs().len() >= 3, "{}: {} runs", enc.name, enc.runs().len());
    }
}

/// Two tasks in one study: cells, results and the report are per task, and a rerun reuses every cell.
#[test]
fn a_two_task_study_reports_each_task_and_their_mean_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    let (manifest, _, _) = common::prepared(data.path());
    let text = format!(
        r#"[study]
name = "tasks"
out = "{out}"
device = "cpu"

[data]
manifest = "{manifest}"

[[encoder]]
name = "state"
control = "state"

[[encoder]]
name = "blind"
control = "blind"

[eval]
tasks = ["sdoor_open", "light_on"]
demo_counts = [2]
val_demos = 1
bc_steps = 20
eval_every = 10
val_episodes = 1
episodes = 2
shift_episodes = 1
image_size = 64
shifts = ["none", "hard"]
"#,
        out = dir.path().join("study").display(),
        manifest = manifest.display(),
    );
    let file = dir.path().join("tasks.toml");
    std::fs::write(&file, text).unwrap();
    run_study(&file);
    let study = dir.path().join("study");
    let names: Vec<String> = cells(&study).iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    assert_eq!(names.len(), 4, "{names:?}");
    assert!(names.contains(&"light_on__state__seed0__demos2__left.json".to_owned()) && names.contains(&"state__seed0__demos2__left.json".to_owned()), "{names:?}");
    let (_, results) = report::load_results(&study.join("eval/results.json")).unwrap();
    let tasks: std::collections::BTreeSet<_> = results.iter().map(|r| r.task).collect();
    assert_eq!(tasks.len(), 2);
    // 2 representations x 2 tasks x 2 conditions.
    assert_eq!(results.len(), 8);
    assert!(study.join("kitchen_demos/size64/light_on").is_dir() && study.join("kitchen_demos/size64/sdoor_open").is_dir(), "demos are cached per task");
    let md = std::fs::read_to_string(study.join("report.md")).unwrap();
    assert!(md.contains("## Mean over the 2 tasks") && md.contains("## Task `light_on`") && md.contains("**light_on**: **Instrument check"), "{md}");
    assert!(study.join("figure2_light_on.png").is_file() && study.join("figure2.png").is_file());
    let before = episodes_of(&study.join("eval/results.json"));
    let first = cells(&study)[0].clone();
    let mtime = std::fs::metadata(&first).unwrap().modified().unwrap();
    run_study(&file);
    assert_eq!(std::fs::metadata(&first).unwrap().modified().unwrap(), mtime, "a finished cell was recomputed");
    assert_eq!(episodes_of(&study.join("eval/results.json")), before);
}

/// A study of controls only (no rendering but the pixels control's), nine short cells.
fn workers_study(dir: &Path) -> PathBuf {
    let text = format!(
        r#"[study]
name = "workers"
out = "{out}"
device = "cpu"

[data]
manifest = "{out}/absent.jsonl"

[[encoder]]
name = "state"
control = "state"

[[encoder]]
name = "blind"
control = "blind"

[[encoder]]
name = "pixels"
control = "pixels"

[eval]
seeds = [0, 1, 2]
demo_counts = [2]
val_demos = 1
bc_steps = 200
eval_every = 100
val_episodes = 2
episodes = 4
shift_episodes = 2
image_size = 32
shifts = ["none", "wood"]
"#,
        out = dir.join("study").display(),
    );
    let file = dir.join("workers.toml");
    std::fs::write(&file, text).unwrap();
    file
}

/// Demos recorded, as a worker's log says.
fn demos_recorded(log: &str) -> usize {
    log.lines().filter_map(|l| l.split("recorded ").nth(1)?.split(' ').next()?.parse::<usize>().ok()).sum()
}

/// The parent of process `pid` (its supervisor: `egossl study` runs its work in a child of itself).
fn parent_of(pid: u32) -> Option<u32> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    stat.rsplit_once(')')?.1.split_whitespace().nth(1)?.parse().ok()
}

/// The cell a worker is inside: its claim's holder is one `owner` names (as whatever names
/// the worker), its log has begun, its result is not written; with the owner and the holder's pid.
fn cell_in_progress_of<T>(eval: &Path, owner: impl Fn(u32) -> Option<T>) -> Option<(String, T, u32)> {
    for entry in std::fs::read_dir(eval.join("cells")).ok()?.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some((cell, _)) = name.split_once(".claim.") else { continue };
        let Ok(holder) = serde_json::from_str::<egossl::claim::Holder>(&std::fs::read_to_string(entry.path()).unwrap_or_default()) else { continue };
        let Some(ours) = owner(holder.pid) else { continue };
        if eval.join("logs").join(cell).is_dir() && !eval.join("cells").join(format!("{cell}.json")).exists() {
            return Some((cell.to_owned(), ours, holder.pid));
        }
    }
    None
}

/// The cell a worker is inside whose claim is held by one of `pids` or by its worker child: with that pid and the claim's holder.
fn cell_in_progress(eval: &Path, pids: &[u32]) -> Option<(String, u32, u32)> {
    cell_in_progress_of(eval, |pid| [Some(pid), parent_of(pid)].into_iter().flatten().find(|p| pids.contains(p)))
}

/// Three workers on one study folder, one SIGKILLed inside a cell: the
/// others take its claim over and finish, the demos are recorded once, and
/// results.json is byte for byte a single worker's.
#[test]
fn three_workers_one_killed_in_a_cell_give_one_workers_results() {
    let dir = tempfile::tempdir().unwrap();
    let file = workers_study(dir.path());
    let study = dir.path().join("study");
    let args = ["study", file.to_str().unwrap(), "--only", "eval", "--lease", "3"];
    let single = Command::new(env!("CARGO_BIN_EXE_egossl")).args(args).output().unwrap();
    assert!(single.status.success(), "{}", String::from_utf8_lossy(&single.stderr));
    let single_log = String::from_utf8_lossy(&single.stdout).into_owned();
    let expected = std::fs::read(study.join("eval/results.json")).unwrap();
    let needed = demos_recorded(&single_log);
    assert!(needed >= 3, "2 demos + 1 held out: {single_log}");
    std::fs::rename(&study, dir.path().join("single")).unwrap();

    // A tiny cell can finish between the poll that saw it claimed and the kill: then the kill
    // proves nothing, so the three workers start again on a fresh folder (at most 5 tries).
    let mut tries = 0;
    let (workers, victim, cell, pid, killed) = loop {
        tries += 1;
        let mut workers: Vec<std::process::Child> = (0..3).map(|_| Command::new(env!("CARGO_BIN_EXE_egossl")).args(args).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped()).spawn().unwrap()).collect();
        let pids: Vec<u32> = workers.iter().map(|w| w.id()).collect();
        let started = Instant::now();
        let (cell, ours, pid) = loop {
            if let Some(found) = cell_in_progress(&study.join("eval"), &pids) {
                break found;
            }
            assert!(workers.iter_mut().all(|w| w.try_wait().unwrap().is_none()), "a worker ended before any was seen inside a cell");
            assert!(started.elapsed() < Duration::from_secs(300), "no worker inside a cell after 5 minutes");
            std::thread::sleep(Duration::from_millis(20));
        };
        // Killing the supervisor takes its worker child with it (the claim's holder, `pid`).
        let victim = pids.iter().position(|&p| p == ours).unwrap();
        workers[victim].kill().unwrap();
        let killed = workers[victim].wait_with_output_after_kill();
        if !study.join("eval/cells").join(format!("{cell}.json")).exists() {
            break (workers, victim, cell, pid, killed);
        }
        assert!(tries < 5, "killed after its cell was written in {tries} tries: the test proves nothing");
        for w in workers.iter_mut() {
            let _ = w.kill();
            let _ = w.wait();
        }
        std::fs::remove_dir_all(&study).unwrap();
    };
    let mut logs = vec![killed];
    for (i, w) in workers.into_iter().enumerate().filter(|(i, _)| *i != victim) {
        let out = w.wait_with_output().unwrap();
        assert!(out.status.success(), "worker {i}: {}", String::from_utf8_lossy(&out.stderr));
        logs.push(String::from_utf8_lossy(&out.stdout).into_owned());
    }
    assert_eq!(std::fs::read(study.join("eval/results.json")).unwrap(), expected, "three workers' results.json differs from one worker's");
    assert!(logs[1..].iter().any(|l| l.contains("took over") && l.contains(&cell) && l.contains(&format!("pid {pid}"))), "no survivor took over {cell} from pid {pid}:\n{}", logs.join("\n---\n"));
    assert_eq!(logs.iter().map(|l| demos_recorded(l)).sum::<usize>(), needed, "the demos were recorded more than once:\n{}", logs.join("\n---\n"));
    let status = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["study", file.to_str().unwrap(), "--status"]).output().unwrap();
    let status = String::from_utf8_lossy(&status.stdout);
    assert!(status.contains("cells: 9 done, 0 claimed, 0 left of 9; 0 live worker(s)") && status.contains("cost per cell: mean"), "{status}");
    // Every real cell saved where its time went, its closed-loop env steps among it.
    assert!(status.contains("where a cell's time went (mean of 9 cells):") && status.contains("test rollouts"), "{status}");
    let env_steps: u64 = status.split("rollouts: ").nth(1).and_then(|rest| rest.split(' ').next()).and_then(|n| n.parse().ok()).unwrap_or(0);
    assert!(env_steps > 0, "no closed-loop env steps in the cost line: {status}");
    assert!(std::fs::read_dir(study.join("eval/cells")).unwrap().flatten().all(|e| !e.file_name().to_string_lossy().contains(".claim.")), "claims left behind");
}

/// `wait_with_output` for a child killed on purpose: its stdout so far.
trait KilledOutput {
    fn wait_with_output_after_kill(&mut self) -> String;
}

impl KilledOutput for std::process::Child {
    fn wait_with_output_after_kill(&mut self) -> String {
        use std::io::Read;
        self.wait().unwrap();
        let mut text = String::new();
        if let Some(mut out) = self.stdout.take() {
            out.read_to_string(&mut text).unwrap();
        }
        text
    }
}

/// A worker of another study file on a folder where a worker is live stops
/// with what differs, and writes nothing there.
#[test]
fn a_worker_of_another_grid_stops_naming_the_difference() {
    let dir = tempfile::tempdir().unwrap();
    let file = workers_study(dir.path());
    let study = dir.path().join("study");
    let mut first = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["study", file.to_str().unwrap(), "--only", "eval"]).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null()).spawn().unwrap();
    let started = Instant::now();
    while !study.join("eval/grid.json").exists() {
        assert!(first.try_wait().unwrap().is_none() && started.elapsed() < Duration::from_secs(120), "the first worker never wrote its grid");
        std::thread::sleep(Duration::from_millis(20));
    }
    let grid = std::fs::read(study.join("eval/grid.json")).unwrap();
    let other = dir.path().join("other.toml");
    std::fs::write(&other, std::fs::read_to_string(&file).unwrap().replace("episodes = 4", "episodes = 5")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["study", other.to_str().unwrap(), "--only", "eval"]).output().unwrap();
    first.kill().unwrap();
    first.wait().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && stderr.contains("a live worker runs another grid") && stderr.contains("protocol field(s) episodes"), "{stderr}");
    assert_eq!(std::fs::read(study.join("eval/grid.json")).unwrap(), grid, "the live grid was replaced");
    assert!(!study.join("study.toml").exists() || std::fs::read_to_string(study.join("study.toml")).unwrap().contains("episodes = 4"), "the other study file was recorded in the folder");
}

/// One study process owns its folder (pretrain, report, a whole study); eval-only workers share it by design.
#[test]
fn a_second_study_process_fails_naming_the_owner_while_status_still_reads() {
    let dir = tempfile::tempdir().unwrap();
    let file = workers_study(dir.path());
    let study = dir.path().join("study");
    std::fs::create_dir_all(&study).unwrap();
    let _owner = egossl::util::FolderLock::acquire(&study, "study").unwrap();
    for stage in [None, Some("report"), Some("pretrain")] {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_egossl"));
        cmd.args(["study", file.to_str().unwrap()]);
        cmd.args(stage.map(|s| vec!["--only", s]).unwrap_or_default());
        let out = cmd.output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains("another process owns it") && stderr.contains(&format!("pid {}", std::process::id())), "{stage:?}: {stderr}");
    }
    assert!(!study.join("study.toml").exists(), "the refused process wrote into the folder");
    let status = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["study", file.to_str().unwrap(), "--status"]).output().unwrap();
    assert!(String::from_utf8_lossy(&status.stderr).contains("no worker has started this eval yet"), "{}", String::from_utf8_lossy(&status.stderr));
}

/// A native crash inside a cell costs that cell's attempt, not the run: the
/// supervisor restarts the worker, which retries the cell once (and says
/// so); a cell that crashes on both attempts is saved as failed, named in
/// results.json and the report, and every other cell still finishes, with
/// results equal to an uncrashed run's.
#[test]
fn a_crash_in_a_cell_is_retried_once_and_a_second_crash_fails_that_cell_alone() {
    let dir = tempfile::tempdir().unwrap();
    let file = workers_study(dir.path());
    // Without the `pixels` row nothing renders: the supervisor's path is the point here, and the suite stays quick.
    let text = std::fs::read_to_string(&file).unwrap().replace("[[encoder]]\nname = \"pixels\"\ncontrol = \"pixels\"\n", "");
    assert!(!text.contains("pixels"), "{text}");
    std::fs::write(&file, text).unwrap();
    let study = dir.path().join("study");
    let clean = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["study", file.to_str().unwrap(), "--only", "eval"]).output().unwrap();
    assert!(clean.status.success(), "{}", String::from_utf8_lossy(&clean.stderr));
    let clean_cell = |name: &str| std::fs::read_to_string(study.join("eval/cells").join(format!("{name}.json"))).unwrap();
    let expected_blind = clean_cell("blind__seed1__demos2__left");
    std::fs::remove_dir_all(study.join("eval")).unwrap();

    let (retried, failing) = ("blind__seed1__demos2__left", "state__seed2__demos2__left");
    let out = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["study", file.to_str().unwrap(), "--only", "eval"]).env("EGOSSL_FAULT_SEGV", format!("{retried}@1,{failing}")).output().unwrap();
    let log = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "the study did not finish after the crashes:\n{log}");
    for line in [
        format!("died of SIGSEGV in {}; restarting the worker, retrying it (attempt 2 of 2)", study.join("eval/cells").join(retried).display()),
        format!("cell {retried}: attempt 2 of 2 after a native crash (SIGSEGV"),
        format!("cell {failing}: crashed its worker 2 times (SIGSEGV"),
    ] {
        assert!(log.contains(&line), "no line `{line}` in:\n{log}");
    }
    assert_eq!(log.matches("[supervisor] the worker").count(), 3, "one crash of {retried} and two of {failing}:\n{log}");
    // The retried cell's results are the uncrashed run's, but for its wall time and where it went.
    let without_timings = |text: &str| {
        let mut cell: serde_json::Value = serde_json::from_str(text).unwrap();
        let fields = cell.as_object_mut().unwrap();
        assert!(fields.remove("seconds").is_some() && fields.remove("cost").is_some(), "a finished cell records its wall time and cost: {text}");
        cell
    };
    assert_eq!(without_timings(&clean_cell(retried)), without_timings(&expected_blind));
    let saved: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(study.join("eval/results.json")).unwrap()).unwrap();
    let failed = saved["failed_cells"].as_array().unwrap();
    assert_eq!(failed.len(), 1, "{failed:?}");
    assert_eq!(failed[0]["cell"], failing);
    let runs = saved["runs"].as_array().unwrap();
    assert!(runs.iter().all(|r| !(r["encoder"] == "state" && r["seed"] == 2)), "the failed cell has runs in results.json");
    assert_eq!(runs.iter().filter(|r| r["encoder"] == "blind").count(), 3 * 2, "blind: 3 seeds x 2 conditions");
    let drawn = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["study", file.to_str().unwrap(), "--only", "report"]).output().unwrap();
    assert!(drawn.status.success(), "{}", String::from_utf8_lossy(&drawn.stderr));
    let report = std::fs::read_to_string(study.join("report.md")).unwrap();
    assert!(report.contains("1 cell(s) failed and are left out of every table below") && report.contains(&format!("`{failing}`")), "{report}");
}

/// The SLURM job whose task process `pid` is (from its environment), if any.
fn slurm_job_of(pid: u32) -> Option<String> {
    let environ = std::fs::read(format!("/proc/{pid}/environ")).ok()?;
    environ.split(|&b| b == 0).find_map(|v| v.strip_prefix(b"SLURM_JOB_ID=").map(|id| String::from_utf8_lossy(id).into_owned()))
}

/// The cell a SLURM task is inside (claimed by a live process of a SLURM job): (cell, job id).
fn cell_in_a_slurm_job(eval: &Path) -> Option<(String, String)> {
    cell_in_progress_of(eval, slurm_job_of).map(|(cell, job, _)| (cell, job))
}

/// scripts/slurm_study_eval.sbatch on a real SLURM cluster: `--submit 3`
/// makes an array of three workers and the report job after it; one array
/// task is signalled inside a cell (SIGTERM, as SLURM does before a time
/// limit), requeues itself and comes back; the report runs once the array has
/// succeeded, and results.json is byte for byte one local worker's.
#[test]
fn a_slurm_array_of_three_workers_one_signalled_in_a_cell_gives_one_workers_results() {
    let Some(cluster) = common::slurm::Cluster::start() else { return };
    let dir = tempfile::tempdir().unwrap();
    let file = workers_study(dir.path());
    let study = dir.path().join("study");
    let single = Command::new(env!("CARGO_BIN_EXE_egossl")).args(["study", file.to_str().unwrap(), "--only", "eval"]).output().unwrap();
    assert!(single.status.success(), "{}", String::from_utf8_lossy(&single.stderr));
    let expected = std::fs::read(study.join("eval/results.json")).unwrap();
    std::fs::rename(&study, dir.path().join("single")).unwrap();

    let logs = dir.path().join("logs");
    std::fs::create_dir_all(&logs).unwrap();
    let out = cluster
        .command("bash")
        .args(["scripts/slurm_study_eval.sbatch", "--submit", "3", "--cpus-per-task=1", "--gpus-per-task=0", "--time=15"])
        .arg(format!("--output={}/%x-%A_%a.out", logs.display()))
        .envs([("STUDY", file.display().to_string()), ("EGOSSL", env!("CARGO_BIN_EXE_egossl").to_owned()), ("EGOSSL_LEASE_SECS", "5".to_owned())])
        .output()
        .unwrap();
    let submitted = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(out.status.success(), "--submit: {submitted}{}", String::from_utf8_lossy(&out.stderr));
    // "eval array A (3 workers), report R after it"
    let words: Vec<&str> = submitted.split_whitespace().collect();
    let (array, report) = (words[2].to_owned(), words[6].to_owned());

    let started = Instant::now();
    let (cell, job) = loop {
        if let Some(found) = cell_in_a_slurm_job(&study.join("eval")) {
            break found;
        }
        assert!(started.elapsed() < Duration::from_secs(300), "no array task inside a cell after 5 minutes:\n{}", common::slurm::read_logs(&logs));
        std::thread::sleep(Duration::from_millis(20));
    };
    cluster.run("scancel", &["--signal=TERM", &job]);
    let tasks = cluster.wait_ended(&array, Duration::from_secs(600), &logs);
    let report_job = cluster.wait_ended(&report, Duration::from_secs(300), &logs).remove(0);
    let states: Vec<String> = tasks.iter().map(|t| format!("{} {} exit {} restarts {}", t["JobId"], t["JobState"], t["ExitCode"], t["Restarts"])).collect();
    println!("array {array}: {}\nreport {report}: {} exit {}\nsignalled job {job} in {cell}\n{}", states.join("; "), report_job["JobState"], report_job["ExitCode"], cluster.completions());
    let text = common::slurm::read_logs(&logs);
    assert!(tasks.iter().all(|t| t["JobState"] == "COMPLETED" && t["ExitCode"] == "0:0"), "{states:?}\n{text}");
    let signalled = tasks.iter().find(|t| t["JobId"] == job).unwrap_or_else(|| panic!("job {job} is not an array task: {states:?}"));
    assert_eq!(signalled["Restarts"], "1", "the signalled task requeued once: {states:?}\n{text}");
    assert!(text.contains(&format!("requeueing job {job}")), "{text}");
    assert_eq!((report_job["JobState"].as_str(), report_job["ExitCode"].as_str()), ("COMPLETED", "0:0"), "{text}");
    assert!(report_job["Dependency"] == "(null)" && report_job["StartTime"] >= tasks.iter().map(|t| t["EndTime"].clone()).max().unwrap(), "the report started before the array ended: {report_job:?}");
    assert_eq!(std::fs::read(study.join("eval/results.json")).unwrap(), expected, "the SLURM workers' results.json differs from one local worker's");
}
