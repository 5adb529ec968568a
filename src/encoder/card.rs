//! The model card (`README.md`) every encoder folder carries: where the
//! weights came from (run, objective, data, step, recipe; or the imported
//! file), the embedding and its preprocessing, the eval numbers a study or
//! `egossl eval` measured for it when given, and how to load it. It opens
//! with the Hugging Face hub's YAML header (`library_name: timm`), so the
//! folder uploads to the hub as it is.

use std::path::PathBuf;

use serde_json::Value;

use super::EncoderConfig;

/// The eval rows a card reports, as plain data (`eval::report::card_evaluation`
/// draws them from a results file): the encoder's own row of Figure 2 and,
/// for scale, the random-init rows of the same results, as a markdown table.
pub struct Evaluation {
    pub results_file: PathBuf,
    pub row: String,
    pub table_markdown: String,
}

fn text(source: &std::collections::BTreeMap<String, Value>, key: &str) -> Option<String> {
    source.get(key).map(|v| v.as_str().map(str::to_owned).unwrap_or_else(|| v.to_string()))
}

fn origin(config: &EncoderConfig) -> String {
    let s = &config.source;
    let arch = format!("{} (patch {}, {} px)", config.model.arch, config.model.patch_size, config.model.img_size);
    if let Some(run) = text(s, "run") {
        let objective = text(s, "objective").unwrap_or_default().to_uppercase();
        let data = text(s, "data").map(|d| format!(" on `{d}`")).unwrap_or_default();
        let step = text(s, "step").unwrap_or_else(|| "?".into());
        let network = text(s, "network").map(|n| format!(", its {n} network")).unwrap_or_default();
        format!("{arch} pretrained by egossl with {objective}{data}: run `{run}` at step {step}{network}.")
    } else if let Some(file) = text(s, "imported") {
        format!("{arch} imported from the public checkpoint `{file}` ({} layout).", text(s, "layout").unwrap_or_default())
    } else if let Some(seed) = text(s, "random_init_seed") {
        format!("{arch} at random initialisation (seed {seed}): a baseline, not a trained encoder.")
    } else {
        format!("{arch} trained by egossl (see `source` below).")
    }
}

fn source_table(config: &EncoderConfig) -> String {
    let mut md = String::from("| field | value |\n|---|---|\n");
    for (key, value) in config.source.iter().filter(|(k, _)| k.as_str() != "recipe") {
        let value = value.as_str().map(str::to_owned).unwrap_or_else(|| value.to_string());
        md.push_str(&format!("| {key} | `{}` |\n", value.replace('|', "\\|")));
    }
    md
}

fn evaluation_section(evaluation: Option<&Evaluation>) -> String {
    let Some(e) = evaluation else {
        return "Not evaluated when this folder was written. `egossl export RUN --out DIR --results STUDY/eval/results.json --row NAME` adds a study's numbers here.\n".into();
    };
    format!(
        "FrankaKitchen sliding-door behaviour-cloning probe with the Kitchen-Shift visual shifts (egossl's protocol, docs/EVAL.md), row `{}` of `{}`. \
         Each cell is k/n test episodes at the BC checkpoint chosen on validation episodes, the draws behind them (starts, policy seeds, pretraining runs) and a 95% interval (Wilson for one run, seed and condition, else Wilson at the effective episodes a cluster bootstrap measures; docs/EVAL.md); \
         two rows differ only where their intervals (better: the report's paired comparisons) say so.\n\n{}",
        e.row,
        e.results_file.display(),
        e.table_markdown
    )
}

/// The card's markdown for the folder `folder_name`.
pub fn render(config: &EncoderConfig, folder_name: &str, evaluation: Option<&Evaluation>) -> String {
    let objective = text(&config.source, "objective").unwrap_or_else(|| "encoder".into());
    let recipe = text(&config.source, "recipe").map(|r| format!("## Recipe\n\n```toml\n{}\n```\n\n", r.trim_end())).unwrap_or_default();
    format!(
        "---\nlibrary_name: timm\nlicense: other\ntags:\n- image-feature-extraction\n- timm\n- egossl\n- {objective}\n---\n\n\
         # {folder_name}\n\n{origin}\n\n\
         ## Load it\n\n```python\nimport timm\nmodel = timm.create_model(\"local-dir:{folder_name}\", pretrained=True).eval()  # or \"hf-hub:USER/{folder_name}\" once uploaded\n\
         transform = timm.data.create_transform(**timm.data.resolve_data_config({{}}, model=model))\nfeatures = model(transform(image).unsqueeze(0))  # [1, {dim}]\n```\n\n\
         The weights are also a plain state dict with timm's names (`model.safetensors`; a ResNet's names are torchvision's, without `fc`).\n\n\
         ## Embedding\n\n{dim} dims: {pooling}. Preprocessing: {preprocess} (mean {mean:?}, std {std:?}).\n\n\
         ## Evaluation\n\n{evaluation}\n\
         ## Source\n\n{source}\n{recipe}",
        origin = origin(config),
        dim = config.embed_dim,
        pooling = match (config.model.arch.is_vit(), config.pooling) {
            (true, super::Pooling::Cls) => "the CLS token after the final LayerNorm",
            (true, super::Pooling::Mean) => "the mean of the patch tokens after the final LayerNorm",
            (false, _) => "global average pool of the last stage",
        },
        preprocess = config.preprocess,
        mean = config.mean,
        std = config.std,
        evaluation = evaluation_section(evaluation),
        source = source_table(config),
    )
}
