//! Evaluation on FrankaKitchen: the environment (`kitchen`), the scripted
//! expert and its cached demonstrations (`expert`), the behaviour-cloning
//! probe (`bc`) and the visual shifts (`shifts`). docs/EVAL.md has the protocol.

pub mod attention;
pub mod bc;
pub mod expert;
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
    let mut reps: Vec<(String, Representation)> = Vec::new();
    for s in sources {
        reps.push((encoder_name(s), Representation::Encoder(crate::encoder::Encoder::load(s, device, crate::objectives::Network::Teacher, None)?)));
    }
    if head_masking {
        for s in sources {
            let variants = attention::head_masking_variants(&encoder_name(s), || crate::encoder::Encoder::load(s, device, crate::objectives::Network::Teacher, None), p.image_size, View::Left)?;
            reps.extend(variants.into_iter().map(|(n, e)| (n, Representation::Encoder(e))));
        }
    }
    if random_baseline {
        if let Some(first) = sources.first() {
            let random = crate::encoder::Encoder::random_like(&crate::encoder::Encoder::load(first, device, crate::objectives::Network::Teacher, None)?, 0)?;
            reps.push((format!("{}_random_init", encoder_name(first)), Representation::Encoder(random)));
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
        reps.push((c.name().to_owned(), rep));
    }
    let t = std::time::Instant::now();
    let results = protocol::run(&reps, &p, &demos.join(format!("size{}", p.image_size)), out, rollouts::default_workers(), true)?;
    report::save_results(&out.join("results.json"), &p, &results)?;
    let md = report::write(out, "Sliding door eval", &p, &results)?;
    println!("{md}");
    rollouts::print_rate();
    println!("eval took {:.0} s; wrote {}/results.json, report.md, figure2.png", t.elapsed().as_secs_f64(), out.display());
    Ok(())
}
