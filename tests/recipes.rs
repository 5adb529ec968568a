//! Recipe parsing: valid files resolve with defaults; every malformed case
//! names file, line and field.

use std::path::{Path, PathBuf};

use egossl::config::Recipe;
use egossl::toml_lines::find_key_line;
use egossl::objectives::ObjectiveConfig;

fn write_manifest(dir: &Path) -> PathBuf {
    let m = dir.join("manifest.jsonl");
    std::fs::write(&m, "").unwrap();
    m
}

fn recipe_text(manifest: &Path, extra_dino: &str) -> String {
    format!(
        r#"[run]
name = "t"
epochs = 2

[data]
manifest = "{}"
batch_size = 4

[model]
arch = "vit_tiny"
img_size = 64

[objective]
kind = "dino"
out_dim = 128
{extra_dino}
"#,
        manifest.display()
    )
}

fn parse(text: &str, overrides: &[&str]) -> Result<Recipe, egossl::config::RecipeError> {
    let overrides: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
    Recipe::parse(Path::new("r.toml"), text, &overrides)
}

#[test]
fn local_crops_and_crop_sizes_are_bounded_before_the_loader_allocates() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = dir.path().join("m.jsonl");
    std::fs::write(&manifest, "").unwrap();
    let e = parse(&recipe_text(&manifest, "local_crops = 100000"), &[]).unwrap_err().to_string();
    assert!(e.contains("objective.local_crops") && e.contains("at most 32"), "{e}");
    let e = parse(&recipe_text(&manifest, "global_size = 100000"), &[]).unwrap_err().to_string();
    assert!(e.contains("objective.global_size"), "{e}");
    assert!(parse(&recipe_text(&manifest, "local_crops = 8"), &[]).is_ok());
}

#[test]
fn valid_recipe_gets_documented_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let r = parse(&recipe_text(&write_manifest(dir.path()), ""), &[]).unwrap();
    assert_eq!(r.run.device, "auto");
    assert_eq!(r.data.workers, 2);
    let ObjectiveConfig::Dino(d) = &r.objective else { panic!("a DINO recipe: {:?}", r.objective) };
    assert_eq!(d.out_dim, 128);
    assert_eq!(d.student_temp, 0.1);
    assert_eq!(d.local_crops, 8);
    assert_eq!(r.optim.clip_grad, 3.0);
    // The resolved recipe round-trips through its own TOML.
    let again = parse(&r.to_toml(), &[]).unwrap();
    assert_eq!(again, r);
}

#[test]
fn unknown_key_names_line_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let text = recipe_text(&write_manifest(dir.path()), "teacher_tmp = 0.04");
    let e = parse(&text, &[]).unwrap_err();
    assert_eq!(e.line, Some(16), "{e}");
    let msg = e.to_string();
    assert!(msg.contains("r.toml:16") && msg.contains("teacher_tmp"), "{msg}");
    assert!(msg.contains("teacher_temp"), "should list what is allowed: {msg}");
}

#[test]
fn wrong_type_names_line() {
    let dir = tempfile::tempdir().unwrap();
    let text = recipe_text(&write_manifest(dir.path()), "").replace("batch_size = 4", "batch_size = \"four\"");
    let e = parse(&text, &[]).unwrap_err();
    assert_eq!(e.line, Some(7), "{e}");
}

#[test]
fn out_of_range_value_names_field_line_and_allowed() {
    let dir = tempfile::tempdir().unwrap();
    let text = recipe_text(&write_manifest(dir.path()), "teacher_temp = 0.1");
    let e = parse(&text, &[]).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("objective.teacher_temp"));
    assert_eq!(e.line, Some(16));
    assert!(e.to_string().contains("0.07"), "{e}");
}

#[test]
fn missing_data_path_is_reported_before_any_work() {
    let text = recipe_text(Path::new("/nonexistent/manifest.jsonl"), "");
    let e = parse(&text, &[]).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("data.manifest"));
    assert_eq!(e.line, Some(6));
}

#[test]
fn bad_device_and_arch_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let text = recipe_text(&write_manifest(dir.path()), "");
    let e = parse(&text, &["run.device=gpu0"]).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("run.device"));
    assert!(e.to_string().contains("cuda:N"));
    let e = parse(&text, &["model.arch=vit_huge"]).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("model.arch"));
}

#[test]
fn overrides_change_fields_and_are_validated() {
    let dir = tempfile::tempdir().unwrap();
    let text = recipe_text(&write_manifest(dir.path()), "");
    let r = parse(&text, &["objective.local_crops=2", "run.name=other", "optim.betas=[0.9, 0.95]", "run.device=cuda:1"]).unwrap();
    assert!(matches!(&r.objective, ObjectiveConfig::Dino(d) if d.local_crops == 2), "{:?}", r.objective);
    assert_eq!(r.run.name, "other");
    assert_eq!(r.optim.betas, [0.9, 0.95]);
    assert_eq!(r.run.device, "cuda:1");
    assert!(parse(&text, &["objective.local_crops=-1"]).is_err());
    assert!(parse(&text, &["objective.nonsense=1"]).is_err());
    let e = parse(&text, &["no_equals_sign"]).unwrap_err();
    assert!(e.to_string().contains("section.key=value"), "{e}");
}

#[test]
fn syntax_error_names_line() {
    let e = parse("[run]\nname = \"x\"\nepochs = = 3\n", &[]).unwrap_err();
    assert_eq!(e.line, Some(3), "{e}");
}

#[test]
fn missing_required_field_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let text = recipe_text(&write_manifest(dir.path()), "").replace("epochs = 2\n", "");
    let e = parse(&text, &[]).unwrap_err();
    assert!(e.to_string().contains("epochs"), "{e}");
}

#[test]
fn key_lines_are_found_per_section() {
    let text = "[a]\nx = 1\n[b]\nx = 2\n  y=3\n";
    assert_eq!(find_key_line(text, "a.x"), Some(2));
    assert_eq!(find_key_line(text, "b.x"), Some(4));
    assert_eq!(find_key_line(text, "b.y"), Some(5));
    assert_eq!(find_key_line(text, "b.z"), None);
}

#[test]
fn shipped_recipes_parse_apart_from_their_data() {
    for entry in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/recipes")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") || path.file_name().unwrap().to_string_lossy().starts_with("study") {
            continue;
        }
        let dir = tempfile::tempdir().unwrap();
        let m = write_manifest(dir.path());
        let set = format!("data.manifest={}", m.display());
        let text = std::fs::read_to_string(&path).unwrap();
        Recipe::parse(&path, &text, &[set]).unwrap_or_else(|e| panic!("{e}"));
    }
}

#[test]
fn a_zero_checkpoint_interval_and_run_names_that_escape_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let text = recipe_text(&write_manifest(dir.path()), "");
    let e = parse(&text, &["checkpoint.every_steps=0"]).unwrap_err().to_string();
    assert!(e.contains("checkpoint.every_steps") && e.contains("at least 1"), "{e}");
    for name in ["..", ".", "a/b", "../x", ""] {
        let e = parse(&text, &[&format!("run.name=\"{name}\"")]).unwrap_err().to_string();
        assert!(e.contains("run.name"), "run.name = {name:?}: {e}");
    }
    assert!(parse(&text, &["run.name=\"dino_v1.2-a\""]).is_ok());
}

#[test]
fn ranges_the_code_relies_on_are_checked_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let text = recipe_text(&write_manifest(dir.path()), "");
    for (set, field) in [
        (vec!["model.patch_size=16", "objective.local_size=8"], "objective.local_size"),
        (vec!["model.patch_size=16", "objective.global_size=8"], "objective.global_size"),
        (vec!["data.prefetch=1000000000000"], "data.prefetch"),
        (vec!["model.img_size=1000000"], "model.img_size"),
    ] {
        let e = parse(&text, &set).expect_err(&format!("{set:?} was accepted"));
        assert_eq!(e.field.as_deref(), Some(field), "{set:?}: {e}");
    }
    // A GPU that is not there is an error naming the device asked for (the callers add the field: run.device, --device, study.device), not a panic in tch.
    let err = format!("{:#}", egossl::config::probe_device("cuda:99").unwrap_err());
    assert!(err.contains("device `cuda:99`") && err.contains("CUDA device 99"), "{err}");
    assert_eq!(egossl::config::probe_device("cpu").unwrap(), tch::Device::Cpu);
}

#[test]
fn another_objective_s_settings_are_an_error_naming_the_key_and_line() {
    let dir = tempfile::tempdir().unwrap();
    // `out_dim` is DINO's: under kind = "mae" it is not a setting of the objective.
    let text = recipe_text(&write_manifest(dir.path()), "").replace("kind = \"dino\"", "kind = \"mae\"");
    let e = parse(&text, &[]).unwrap_err();
    assert_eq!(e.line, Some(15), "{e}");
    assert!(e.message.contains("out_dim") && e.message.contains("mask_ratio"), "names the key and what MAE allows: {e}");
    // An unknown kind lists the kinds.
    let e = parse(&recipe_text(&write_manifest(dir.path()), "").replace("kind = \"dino\"", "kind = \"byol\""), &[]).unwrap_err();
    assert!(e.message.contains("byol") && ["dino", "mae", "r3m"].iter().all(|k| e.message.contains(k)), "{e}");
}

#[test]
fn the_old_layout_s_objective_section_is_named_in_a_recipe_and_upgraded_in_a_run_folder() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = write_manifest(dir.path());
    let old = recipe_text(&manifest, "teacher_temp = 0.03").replace("kind = \"dino\"\n", "kind = \"dino\"\n\n[dino]\n");
    let e = parse(&old, &[]).unwrap_err();
    assert_eq!((e.field.as_deref(), e.line), (Some("dino"), Some(16)), "{e}");
    assert!(e.message.contains("[objective]"), "{e}");
    // A finished run's recipe.toml from before the change still loads, with its settings.
    let saved = dir.path().join("recipe.toml");
    std::fs::write(&saved, old.replace("[data]", "[mae]\nmask_ratio = 0.5\n\n[data]")).unwrap();
    let r = Recipe::load_saved(&saved, &[]).unwrap();
    let ObjectiveConfig::Dino(d) = &r.objective else { panic!("{:?}", r.objective) };
    assert_eq!((d.out_dim, d.teacher_temp, d.local_crops), (128, 0.03, 8));
}

#[test]
fn setting_another_kind_starts_that_objective_from_its_defaults() {
    let dir = tempfile::tempdir().unwrap();
    let text = recipe_text(&write_manifest(dir.path()), "local_crops = 4");
    let r = parse(&text, &["objective.kind=mae", "objective.mask_ratio=0.6"]).unwrap();
    let ObjectiveConfig::Mae(m) = &r.objective else { panic!("{:?}", r.objective) };
    assert_eq!((m.mask_ratio, m.decoder_dim), (0.6, 512));
    // The same kind keeps the file's settings.
    let r = parse(&text, &["objective.kind=dino"]).unwrap();
    assert!(matches!(&r.objective, ObjectiveConfig::Dino(d) if d.local_crops == 4 && d.out_dim == 128), "{:?}", r.objective);
}
