//! `egossl bench ...`: throughput measurements reported in docs/PERFORMANCE.md.

use std::path::Path;
use std::time::Instant;

use anyhow::Result;

use crate::data::loader::{format_of_manifest, open_source, Loader, LoaderConfig};
use crate::models::ModelConfig;
use crate::objectives::ObjectiveConfig;

/// Augmented items/s of the loader for one objective's sample spec.
/// Crops are `size` (DINO's local crops `size` x 96 / 224), every other setting the objective's default.
/// With `reference`, the PyTorch loader of benches/reference/loader.py runs the same spec beside it.
/// Returns egossl's items/s and the reference's.
pub fn loader(manifest: &Path, objective: &ObjectiveConfig, batch_size: usize, workers: usize, batches: usize, size: u32, reference: bool) -> Result<(f64, Option<f64>)> {
    let source = open_source(format_of_manifest(manifest), manifest, 1)?;
    let mut objective = objective.clone();
    if let ObjectiveConfig::Dino(d) = &mut objective {
        (d.global_size, d.local_size) = (size, size * 96 / 224);
    }
    let spec = objective.recipe().sample_spec(&ModelConfig { img_size: size as i64, ..ModelConfig::default() });
    let cfg = LoaderConfig { batch_size, workers, prefetch: 2, seed: 0, rank: 0, world_size: 1, drop_last: true };
    let loader = Loader::new(source, spec, cfg)?;
    let per_epoch = loader.batches_per_epoch().max(1);
    let t = Instant::now();
    let mut done = 0;
    'outer: for epoch in 0.. {
        for batch in loader.epoch(epoch, 0) {
            batch?;
            done += 1;
            if done >= batches {
                break 'outer;
            }
        }
        if per_epoch == 0 {
            break;
        }
    }
    let secs = t.elapsed().as_secs_f64();
    let ours = (done * batch_size) as f64 / secs;
    println!(
        "loader {}: {done} batches x {batch_size} items, {workers} workers, crop {size}: {ours:.1} items/s ({:.3} s/batch)",
        objective.name(),
        secs / done.max(1) as f64
    );
    if !reference {
        return Ok((ours, None));
    }
    let spec = serde_json::json!({
        "sample": loader.spec(), "manifest": manifest, "batch_size": batch_size, "workers": workers, "batches": batches,
    });
    let theirs: LoaderTiming = run_reference("benches/reference/loader.py", &spec)?;
    println!(
        "PyTorch DataLoader (PyAV + torchvision v2), same spec: {:.1} items/s ({:.3} s/batch); egossl / PyTorch items/s: {:.2}",
        theirs.items_per_s,
        theirs.s_per_batch,
        ours / theirs.items_per_s
    );
    Ok((ours, Some(theirs.items_per_s)))
}

#[derive(serde::Deserialize)]
struct LoaderTiming {
    items_per_s: f64,
    s_per_batch: f64,
}

/// Runs one of benches/reference/*.py in the bootstrap's venv with `spec`
/// (JSON) as its argument; parses the JSON line it prints last.
fn run_reference<T: serde::de::DeserializeOwned>(script: &str, spec: &serde_json::Value) -> Result<T> {
    use anyhow::Context;
    let python = crate::util::venv_python();
    let out = std::process::Command::new(&python)
        .arg(script)
        .arg(spec.to_string())
        .stderr(std::process::Stdio::inherit())
        .output()
        .with_context(|| format!("cannot run {} (run scripts/bootstrap.sh)", python.display()))?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    anyhow::ensure!(out.status.success(), "the PyTorch reference {script} failed ({}): {stdout}", out.status);
    let last = stdout.lines().last().unwrap_or_default();
    serde_json::from_str(last).with_context(|| format!("{script} printed no timing line: {stdout}"))
}

/// Closed-loop env steps/s of the rollout pool at a protocol's settings:
/// `episodes` unshifted episodes of a fresh (untrained) BC policy on `rep`,
/// each the full horizon (an untrained policy does not succeed), on `workers` threads of `lanes` lock-step environments.
pub fn rollouts(rep: crate::eval::bc::Representation, name: &str, image_size: usize, horizon: usize, episodes: usize, workers: usize, lanes: usize) -> Result<()> {
    use crate::eval::bc::Policy;
    use crate::eval::kitchen::View;
    use crate::eval::rollouts::{Budget, Rollout, RolloutPool};
    use crate::eval::shifts::Shift;
    // The policy's input width: the representation's features of one rendered frame, plus proprioception.
    let mut env = crate::eval::kitchen::Kitchen::new(image_size)?;
    let placement = env.placement(0)?;
    env.reset(&placement);
    let frame = env.render(View::Left)?;
    let width = rep.features(std::slice::from_ref(&frame), &[env.task_state()]).size()[1] + 9;
    let policy = Policy::new(width, 0);
    let task = crate::eval::kitchen::task::Task::SdoorOpen;
    let tasks: Vec<Rollout> = (0..episodes as u64).map(|e| Rollout { task, shift: Shift::None, view: View::Left, seed: 90_000 + e }).collect();
    let (steps, secs, budget) = std::thread::scope(|scope| -> Result<(usize, f64, Budget)> {
        let pool = RolloutPool::start(scope, workers, lanes, image_size)?;
        let t = Instant::now();
        let done = pool.run(&rep, &policy, tasks, horizon)?;
        Ok((done.iter().map(|e| e.steps).sum(), t.elapsed().as_secs_f64(), pool.budget()))
    })?;
    println!("rollouts {name}: {episodes} episodes, {steps} env steps, {workers} workers x {lanes} lanes, render {image_size} px: {:.1} env steps/s", steps as f64 / secs);
    print!("{}", budget_lines(&budget, steps, workers));
    Ok(())
}

/// The closed loop's time per env step by part (one worker's thread time,
/// the workers running side by side), and the env steps/s the machine
/// would reach if that part were all there is, with every worker on it.
fn budget_lines(budget: &crate::eval::rollouts::Budget, steps: usize, workers: usize) -> String {
    let per_step_ms = |secs: f64| secs * 1e3 / steps.max(1) as f64;
    let limit = |secs: f64| if secs > 0.0 { format!("{:.0}", workers as f64 * steps as f64 / secs) } else { "-".into() };
    let mut out = String::from("  per env step (worker thread ms) | limit if it were all (env steps/s, all workers)\n");
    use crate::eval::rollouts::Part;
    let parts = Part::ALL.iter().map(|p| (p.name(), budget.parts[*p as usize])).chain([("bookkeeping", budget.bookkeeping())]);
    for (name, secs) in parts {
        out += &format!("  {name:<16} {:>7.2} ms | {:>6}\n", per_step_ms(secs), limit(secs));
    }
    out += &format!("  {:<16} {:>7.2} ms | {:>6}\n", "all", per_step_ms(budget.work), limit(budget.work));
    out
}

/// `egossl bench rollouts --stress N`: `eval::rollouts::stress` with a line per round.
pub fn stress(episodes: usize, per_round: usize, workers: usize, lanes: usize, image_size: usize) -> Result<()> {
    let t = Instant::now();
    println!("stress: {episodes} pixels episodes in rounds of {per_round}, {workers} workers x {lanes} lanes, render {image_size} px");
    let count = crate::eval::rollouts::stress(episodes, per_round, workers, lanes, image_size, |c| {
        println!("stress: round {}: {} episodes, {} env steps, {} frames on the main thread, {:.0} MiB resident, {:.0} s", c.rounds, c.episodes, c.env_steps, c.main_thread_frames, crate::util::rss_mib(), t.elapsed().as_secs_f64());
    })?;
    println!("stress: no crash in {} rounds, {} episodes, {} env steps ({:.1} env steps/s)", count.rounds, count.episodes, count.env_steps, count.env_steps as f64 / t.elapsed().as_secs_f64());
    Ok(())
}

/// `egossl kitchen render`: the three views as PNG files, and the render rate.
pub fn render(out: &Path, seed: Option<u64>, size: usize, shift: crate::eval::shifts::Shift, task: Option<crate::eval::kitchen::task::Task>) -> Result<()> {
    use crate::eval::kitchen::{Kitchen, Placement, View};
    let mut env = Kitchen::new(size)?;
    let baseline = crate::eval::kitchen::shifts::Baseline::of(&env);
    crate::eval::kitchen::shifts::apply(&mut env, &baseline, shift)?;
    if let Some(task) = task {
        env.set_task(task)?;
    }
    let placement = match seed {
        Some(seed) => env.placement(seed)?,
        None => Placement::nominal(),
    };
    env.reset(&placement);
    if let Some(task) = task {
        let episode = crate::eval::kitchen::expert::run_expert(&mut env, &placement, crate::eval::kitchen::HORIZON, |_, _| Ok(()))?;
        println!("{task}: the expert {} after {} steps ({} at {:.3})", if episode.success { "succeeded" } else { "failed" }, episode.steps, task.joint(), env.task_joint());
    }
    let t = std::time::Instant::now();
    let mut frames = 0;
    for view in View::ALL {
        let img = env.render(view)?;
        let path = std::path::PathBuf::from(format!("{}_{}.png", out.display(), view.name()));
        img.save(&path)?;
        println!("wrote {}", path.display());
    }
    while t.elapsed().as_secs_f64() < 3.0 {
        env.render(View::Front)?;
        frames += 1;
    }
    println!("render: {:.1} fps at {size}x{size}", (frames + 3) as f64 / t.elapsed().as_secs_f64());
    Ok(())
}

/// What `egossl bench step` runs.
#[derive(Clone, Debug)]
pub struct StepBench {
    /// Timed steps, after `warmup` untimed ones.
    pub steps: usize,
    pub warmup: usize,
    /// torch intra-op threads (both sides); None keeps torch's default.
    pub threads: Option<usize>,
    /// Also run the PyTorch reference (benches/reference/step.py) in the venv.
    pub reference: bool,
}

/// One side's timings.
#[derive(Clone, Debug, serde::Deserialize)]
pub struct StepTiming {
    pub median_s: f64,
    pub min_s: f64,
    pub max_s: f64,
    /// Peak resident set of the process, MiB.
    pub peak_rss_mib: f64,
    /// Peak CUDA memory allocated, MiB (None on CPU, or not measurable).
    pub peak_cuda_mib: Option<f64>,
}

/// A batch of the sample spec's exact shapes: standard-normal views (what a
/// normalised image looks like to the model) and distinct captions.
pub fn synthetic_batch(spec: &crate::data::loader::SampleSpec, batch_size: usize) -> crate::data::loader::Batch {
    let (b, frames) = (batch_size as i64, spec.frames.count() as i64);
    let views = spec.crops.iter().map(|c| tch::Tensor::randn([b, frames, 3, c.size as i64, c.size as i64], (tch::Kind::Float, tch::Device::Cpu))).collect();
    let verbs = ["opens the drawer", "picks up the cup", "cuts the onion", "wipes the counter", "turns the tap"];
    let captions = if spec.caption { (0..batch_size).map(|i| format!("{} {}", verbs[i % verbs.len()], i / verbs.len())).collect() } else { Vec::new() };
    crate::data::loader::Batch { views, captions, clip_index: (0..batch_size).collect(), frame_index: vec![(0..frames as usize).collect(); batch_size] }
}

fn shallow(batch: &crate::data::loader::Batch) -> crate::data::loader::Batch {
    crate::data::loader::Batch {
        views: batch.views.iter().map(|v| v.shallow_clone()).collect(),
        captions: batch.captions.clone(),
        clip_index: batch.clip_index.clone(),
        frame_index: batch.frame_index.clone(),
    }
}

/// Median, min and max of step times.
fn summarise(mut seconds: Vec<f64>) -> (f64, f64, f64) {
    seconds.sort_by(f64::total_cmp);
    let n = seconds.len();
    let median = if n % 2 == 1 { seconds[n / 2] } else { (seconds[n / 2 - 1] + seconds[n / 2]) / 2.0 };
    (median, seconds[0], seconds[n - 1])
}

/// The recipe's training step (`train::StepParts`, the code training runs)
/// on a synthetic batch of its exact shapes, no loader: `warmup` untimed
/// steps, then `steps` timed ones.
pub fn step_egossl(recipe: &crate::config::Recipe, bench: &StepBench) -> Result<StepTiming> {
    let device = crate::config::probe_device(&recipe.run.device)?;
    tch::manual_seed(recipe.run.seed as i64);
    let mut parts = crate::train::StepParts::new(recipe, device)?;
    let batch = synthetic_batch(&recipe.objective.recipe().sample_spec(&recipe.model), recipe.data.batch_size);
    let total = (bench.warmup + bench.steps) as u64;
    let bar = crate::progress::Progress::new(total, "bench step", "steps");
    let mut seconds = Vec::new();
    for i in 0..total {
        // Past any epoch-0 special case (DINO's frozen last layer), as in the reference.
        let ctx = crate::objectives::StepContext { step: i + 1, total_steps: total + 1, steps_per_epoch: 1 };
        let started = Instant::now();
        let mut batches = std::iter::repeat_with(|| Ok(shallow(&batch)));
        parts.step(&mut batches, ctx, recipe.optim.base_lr, recipe.optim.weight_decay, None)?;
        if let tch::Device::Cuda(d) = device {
            tch::Cuda::synchronize(d as i64);
        }
        if i >= bench.warmup as u64 {
            seconds.push(started.elapsed().as_secs_f64());
        }
        bar.inc(1);
    }
    bar.finish();
    let (median_s, min_s, max_s) = summarise(seconds);
    Ok(StepTiming { median_s, min_s, max_s, peak_rss_mib: crate::util::peak_rss_mib(), peak_cuda_mib: None })
}

/// How the PyTorch reference runs: eager at a precision, or through `torch.compile` at the recipe's.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Reference {
    Eager(crate::config::Precision),
    Compiled,
}

impl Reference {
    /// The strongest baselines a user would pick on this device: eager at
    /// fp32 and at bf16 autocast (fp16 on CUDA), and inductor at the recipe's precision.
    pub fn all(device: tch::Device) -> [Reference; 3] {
        use crate::config::Precision;
        let half = if device == tch::Device::Cpu { Precision::Bf16 } else { Precision::Fp16 };
        [Reference::Eager(Precision::Fp32), Reference::Eager(half), Reference::Compiled]
    }

    pub fn label(&self) -> String {
        match self {
            Reference::Eager(p) => format!("pytorch eager {}", format!("{p:?}").to_lowercase()),
            Reference::Compiled => "pytorch torch.compile".to_owned(),
        }
    }
}

/// The PyTorch reference of the same step (benches/reference/step.py, in
/// the bootstrap's venv), given the recipe as JSON.
pub fn step_reference(recipe: &crate::config::Recipe, bench: &StepBench, device: tch::Device, how: Reference) -> Result<StepTiming> {
    let precision = match how {
        Reference::Eager(p) => p,
        Reference::Compiled => recipe.run.precision,
    };
    let spec = serde_json::json!({
        "precision": format!("{precision:?}").to_lowercase(),
        "compile": how == Reference::Compiled,
        "recipe": recipe,
        "timm_name": recipe.model.arch.is_vit().then(|| recipe.model.arch.timm_name(recipe.model.patch_size)),
        "device": match device { tch::Device::Cuda(d) => format!("cuda:{d}"), _ => "cpu".to_owned() },
        "steps": bench.steps,
        "warmup": bench.warmup,
        "threads": tch::get_num_threads(),
        "crops": recipe.objective.recipe().sample_spec(&recipe.model).crops.iter().map(|c| c.size).collect::<Vec<_>>(),
        "frames": recipe.objective.recipe().sample_spec(&recipe.model).frames.count(),
    });
    run_reference("benches/reference/step.py", &spec)
}

/// What this machine's cores could do at `precision`, as a FLOP/s figure
/// and how it was reckoned: `threads` cores x clock x FLOPs per cycle per
/// core from the CPU's vendor, family and flags (/proc/cpuinfo). Per cycle,
/// fp32: AVX-512 64 (two 512-bit FMA units: Intel, AMD Zen 5 = family 26),
/// 32 on AMD Zen 4 (family 25: AVX-512 on two 256-bit units), AVX2 + FMA
/// 32; bf16: AMX 1024, AVX-512 BF16 twice the fp32 rate, else the fp32 rate. The clock is the one
/// /proc/cpuinfo reports (a VM may not show the turbo clock): an estimate,
/// printed with its basis. None off Linux or on a GPU.
pub fn theoretical_peak(precision: crate::config::Precision, threads: usize, device: tch::Device) -> Option<(f64, String)> {
    if device != tch::Device::Cpu {
        return None;
    }
    use crate::util::{cpu_has_flag as has, cpuinfo_field as field};
    let (mhz, vendor) = (field("cpu MHz")?.parse::<f64>().ok()?, field("vendor_id").unwrap_or_default());
    let half_width = vendor.contains("AMD") && field("cpu family").and_then(|f| f.parse::<u32>().ok()).is_some_and(|f| f < 26);
    let (fp32, isa) = match (has("avx512f"), has("avx2") && has("fma")) {
        (true, _) if half_width => (32.0, "AVX-512 on 256-bit units (AMD Zen 4)"),
        (true, _) => (64.0, "AVX-512, two FMA units"),
        (false, true) => (32.0, "AVX2 + FMA"),
        _ => (8.0, "SSE"),
    };
    let (per_cycle, isa) = match precision {
        crate::config::Precision::Bf16 if has("amx_bf16") => (1024.0, "AMX bf16".to_owned()),
        crate::config::Precision::Bf16 if has("avx512_bf16") => (2.0 * fp32, format!("AVX-512 BF16 ({isa})")),
        _ => (fp32, isa.to_owned()),
    };
    let peak = threads as f64 * mhz * 1e6 * per_cycle;
    Some((peak, format!("{threads} cores x {:.2} GHz x {per_cycle:.0} FLOP/cycle, {isa}", mhz / 1e3)))
}

/// FLOP/s of a large square matrix product at `precision` here (`n` = 1024,
/// timed over repeats after a warm-up): what the library reaches on the
/// matrix units, the practical ceiling a training step is measured against.
pub fn gemm_flops(precision: crate::config::Precision, device: tch::Device) -> f64 {
    let kind = match precision {
        crate::config::Precision::Bf16 => tch::Kind::BFloat16,
        crate::config::Precision::Fp16 if device != tch::Device::Cpu => tch::Kind::Half,
        _ => tch::Kind::Float,
    };
    let n = 1024i64;
    let (a, b) = (tch::Tensor::randn([n, n], (kind, device)), tch::Tensor::randn([n, n], (kind, device)));
    let sync = || {
        if let tch::Device::Cuda(d) = device {
            tch::Cuda::synchronize(d as i64);
        }
    };
    let _ = a.matmul(&b);
    sync();
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let started = Instant::now();
        for _ in 0..4 {
            let _ = a.matmul(&b);
        }
        sync();
        best = best.min(started.elapsed().as_secs_f64() / 4.0);
    }
    2.0 * (n * n * n) as f64 / best
}

/// `egossl bench step`: egossl's step and (with `reference`) PyTorch's, side by side.
pub fn step(recipe: &crate::config::Recipe, bench: &StepBench) -> Result<()> {
    if let Some(n) = bench.threads {
        tch::set_num_threads(n as i32);
    }
    let device = crate::config::probe_device(&recipe.run.device)?;
    let spec = recipe.objective.recipe().sample_spec(&recipe.model);
    let crops: Vec<String> = spec.crops.iter().map(|c| c.size.to_string()).collect();
    println!(
        "bench step {}: {} (patch {}), batch {} x {} frame(s), crops [{}], {:?} {:?}, {} torch threads, median of {} steps after {} warm-up",
        recipe.objective.name(),
        recipe.model.arch,
        recipe.model.patch_size,
        recipe.data.batch_size,
        spec.frames.count(),
        crops.join(", "),
        device,
        recipe.run.precision,
        tch::get_num_threads(),
        bench.steps,
        bench.warmup
    );
    let line = |name: &str, t: &StepTiming| {
        let cuda = t.peak_cuda_mib.map(|m| format!(", peak CUDA {m:.0} MiB")).unwrap_or_default();
        println!(
            "  {name:<26} {:.3} s/step (min {:.3}, max {:.3}), {:.2} samples/s, peak RSS {:.0} MiB{cuda}",
            t.median_s,
            t.min_s,
            t.max_s,
            recipe.data.batch_size as f64 * recipe.optim.accum_steps as f64 / t.median_s,
            t.peak_rss_mib
        );
    };
    let ours = step_egossl(recipe, bench)?;
    line(&format!("egossl {}", format!("{:?}", recipe.run.precision).to_lowercase()), &ours);
    let mut theirs = Vec::new();
    if bench.reference {
        for how in Reference::all(device) {
            let t = step_reference(recipe, bench, device, how)?;
            line(&how.label(), &t);
            theirs.push((how, t));
        }
        if let Some((how, best)) = theirs.iter().min_by(|a, b| a.1.median_s.total_cmp(&b.1.median_s)) {
            println!("  egossl / best pytorch ({}) step time: {:.2}", how.label(), ours.median_s / best.median_s);
        }
    }
    print_utilisation(recipe, device, &ours, &theirs);
    Ok(())
}

/// The step's FLOPs (counted from the shapes), the FLOP/s each side reached,
/// and that as a share of the machine's ceiling at the precision it ran:
/// the larger of the estimated peak and a large GEMM here (MFU), and of the GEMM alone.
fn print_utilisation(recipe: &crate::config::Recipe, device: tch::Device, ours: &StepTiming, theirs: &[(Reference, StepTiming)]) {
    use crate::config::Precision;
    let batch = recipe.data.batch_size * recipe.optim.accum_steps as usize;
    let Some(flops) = recipe.objective.recipe().step_flops(&recipe.model, batch) else { return };
    println!("  FLOPs per step {:.1} G (counted from the shapes: 3 x the forward of what trains, 1 x the rest)", flops / 1e9);
    let mut ceilings: Vec<(Precision, f64, f64)> = Vec::new();
    let mut ceiling = |precision: Precision| -> (f64, f64) {
        if let Some(&(_, c, g)) = ceilings.iter().find(|(p, _, _)| *p == precision) {
            return (c, g);
        }
        let gemm = gemm_flops(precision, device);
        let peak = theoretical_peak(precision, tch::get_num_threads() as usize, device);
        let shown = peak.as_ref().map(|(p, basis)| format!("; estimated peak {:.1} GFLOP/s ({basis})", p / 1e9)).unwrap_or_default();
        // A GEMM above the estimate means the cores run faster than the reported clock: the GEMM is the ceiling then.
        let beaten = if peak.as_ref().is_some_and(|(p, _)| gemm > *p) { " (the GEMM beats the estimate: the cores run above the clock /proc/cpuinfo reports; MFU is against the GEMM)" } else { "" };
        println!("  {precision:?}: 1024 x 1024 GEMM here {:.1} GFLOP/s{shown}{beaten}", gemm / 1e9);
        let c = peak.map_or(gemm, |(p, _)| p.max(gemm));
        ceilings.push((precision, c, gemm));
        (c, gemm)
    };
    let rows = std::iter::once((format!("egossl {}", format!("{:?}", recipe.run.precision).to_lowercase()), recipe.run.precision, ours))
        .chain(theirs.iter().map(|(how, t)| (how.label(), match how { Reference::Eager(p) => *p, Reference::Compiled => recipe.run.precision }, t)))
        .collect::<Vec<_>>();
    for (name, precision, t) in rows {
        let (c, gemm) = ceiling(precision);
        let achieved = flops / t.median_s;
        println!("  {name:<26} {:.1} GFLOP/s, MFU {:.1}% ({precision:?}), {:.1}% of that GEMM", achieved / 1e9, 100.0 * achieved / c, 100.0 * achieved / gemm);
    }
}
