//! Evaluation on FrankaKitchen: the environment (`kitchen`), the scripted
//! expert and its cached demonstrations (`expert`), the behaviour-cloning
//! probe (`bc`) and the visual shifts (`shifts`). docs/EVAL.md has the protocol.

pub mod attention;
pub mod bc;
pub mod expert;
pub mod fingerprint;
pub mod kitchen;
pub mod protocol;
pub mod report;
pub mod rollouts;
pub mod shifts;
pub mod stats;
pub mod privileged;
pub mod meshes;

use std::path::{Path, PathBuf};

use anyhow::Result;

/// A short, file-safe name for an encoder source: the run folder's name, not `ckpt` or `step-N`.
pub fn encoder_name(path: &Path) -> String {
    let name: String = path.components().rev().take(3).map(|c| c.as_os_str().to_string_lossy().into_owned()).filter(|c| c != "ckpt" && !c.starts_with("step-")).take(1).collect();
    name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

/// The report rows of `sources`: each source's `encoder_name`, and
/// `NAME@step-N` (or `NAME@latest`) where two sources share a run; an error
/// names both sources when two rows would still be one.
pub fn row_names(sources: &[PathBuf]) -> Result<Vec<String>> {
    let plain: Vec<String> = sources.iter().map(|s| encoder_name(s)).collect();
    let checkpoint = |s: &Path| s.components().rev().map(|c| c.as_os_str().to_string_lossy().into_owned()).find(|c| c.starts_with("step-") || c == "final").unwrap_or_else(|| "latest".into());
    let names: Vec<String> = plain.iter().zip(sources).map(|(n, s)| if plain.iter().filter(|m| *m == n).count() > 1 { format!("{n}@{}", checkpoint(s)) } else { n.clone() }).collect();
    for (i, a) in names.iter().enumerate() {
        if let Some(j) = names[..i].iter().position(|b| b == a) {
            anyhow::bail!("{} and {} would both be reported as row `{a}`: give each checkpoint once, or evaluate them in separate `egossl eval` runs", sources[j].display(), sources[i].display());
        }
    }
    Ok(names)
}

/// The one eval path of `eval` and `demo`: encoders from `sources`, their
/// head-masked variants, a random-init copy of the first, and the controls;
/// then the grid, results.json and the report.
pub fn command(sources: &[PathBuf], controls: &[bc::ControlName], p: &crate::eval::protocol::Protocol, out: &Path, demos: &Path, random_baseline: bool, head_masking: bool) -> Result<()> {
    use bc::Representation;
    use kitchen::View;
    let p = p.clone().validated()?;
    if sources.is_empty() && controls.is_empty() {
        anyhow::bail!("give encoders to evaluate, or --controls");
    }
    let device = crate::config::parse_device("auto").unwrap_or(tch::Device::Cpu);
    let names = row_names(sources)?;
    let mut reps: Vec<protocol::Entry> = Vec::new();
    for (s, name) in sources.iter().zip(&names) {
        reps.push(protocol::Entry::single(name, Representation::Encoder(crate::encoder::Encoder::load(s, device, crate::objectives::Network::Teacher, None)?)));
    }
    if head_masking {
        for (s, name) in sources.iter().zip(&names) {
            let variants = attention::head_masking_variants(name, || crate::encoder::Encoder::load(s, device, crate::objectives::Network::Teacher, None), p.image_size, View::Left)?;
            reps.extend(variants.into_iter().map(|(n, e)| protocol::Entry::single(n, Representation::Encoder(e))));
        }
    }
    if random_baseline {
        if let (Some(first), Some(name)) = (sources.first(), names.first()) {
            let random = crate::encoder::Encoder::random_like(&crate::encoder::Encoder::load(first, device, crate::objectives::Network::Teacher, None)?, 0)?;
            reps.push(protocol::Entry::single(format!("{name}_random_init"), Representation::Encoder(random)));
        }
    }
    for c in controls {
        let rep = match c.fixed() {
            Some(fixed) => Representation::Control(fixed),
            None => {
                let dir = out.join("privileged");
                privileged::train_if_missing(&dir, &p)?;
                Representation::Encoder(crate::encoder::Encoder::load(&dir, device, crate::objectives::Network::Teacher, None)?)
            }
        };
        reps.push(protocol::Entry::single(c.name(), rep));
    }
    let t = std::time::Instant::now();
    let results = protocol::run(&reps, &p, &demos.join(format!("size{}", p.image_size)), out, rollouts::default_workers(), true)?;
    report::save_results(&out.join("results.json"), &p, &results)?;
    let md = report::write(out, "Sliding door eval", &p, &results, Some(&crate::util::Provenance::of_this_process()))?;
    println!("{md}");
    rollouts::print_rate();
    println!("eval took {:.0} s; wrote {}/results.json, report.md, figure2.png", t.elapsed().as_secs_f64(), out.display());
    Ok(())
}
