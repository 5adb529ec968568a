//! FrankaKitchen on real MuJoCo: the scene, the expert, the success rule,
//! the shifts' pixels, BC fitting and its randomness, the statistics and
//! the report tables.

use egossl::eval::bc::{rows, Inputs, Policy};
use egossl::eval::kitchen::expert::{run_expert, run_expert_perturbed, Perturbation};
use egossl::eval::kitchen::{episode_success, Kitchen, Placement, View, DT, HORIZON, MAX_JOINT_VELOCITY, SUCCESS_OPENING};
use egossl::eval::protocol::{EpisodeRecord, Evaluation, RunResult};
use egossl::eval::report::{figure2, markdown_table};
use egossl::eval::kitchen::shifts::{self, Baseline};
use egossl::eval::shifts::Shift;
use tch::Tensor;

#[test]
fn the_expert_succeeds_within_the_50_step_horizon_and_its_replay_fails_elsewhere() {
    let mut env = Kitchen::new(64).unwrap();
    assert_eq!(HORIZON, 50);
    assert!(env.task_joint().abs() < 1e-6, "door starts closed");
    let mut wins = 0;
    for seed in 0..100 {
        let placement = env.placement(seed).unwrap();
        assert!(placement.desk_offset.iter().all(|d| d.abs() <= 0.1) && env.data.ncon() <= 4, "seed {seed}: {placement:?}");
        let ep = run_expert(&mut env, &placement, HORIZON, |_, _| Ok(())).unwrap();
        wins += ep.success as usize;
        assert!(ep.steps <= HORIZON);
    }
    assert!(wins >= 98, "the expert succeeded on only {wins} of 100 starts");
    // Its actions from one start, replayed open loop with the desk elsewhere.
    let mut actions = Vec::new();
    let a = Placement::nominal();
    let ep = run_expert(&mut env, &a, HORIZON, |_, act| {
        actions.push(*act);
        Ok(())
    })
    .unwrap();
    assert!(ep.success, "expert failed: {ep:?}");
    env.reset(&Placement { desk_offset: [0.0, 0.09, 0.06], arm_noise: [0.0; 9] });
    for act in &actions {
        env.step(act);
    }
    assert!(!env.success(), "replay succeeded at {:.3} m", env.task_joint());
}

/// The command `step` executed from joint positions `q`, read back from the position targets it set
/// (q + command x 2 pi rad/s x DT, kitchen.rs); NaN where a target was clipped to its joint's range.
fn executed_command(env: &Kitchen, q: &[f64; 9]) -> [f64; 9] {
    let (ctrl, range) = (env.data.ctrl(), env.model().jnt_range());
    std::array::from_fn(|i| if ctrl[i] <= range[i][0] || ctrl[i] >= range[i][1] { f64::NAN } else { (ctrl[i] - q[i]) / (MAX_JOINT_VELOCITY * DT) })
}

/// (executed, recorded) commands of each step but the last of an expert episode.
fn executed_and_recorded(env: &mut Kitchen, placement: &Placement, perturbation: Option<Perturbation>) -> Vec<([f64; 9], [f64; 9])> {
    let mut pairs = Vec::new();
    let mut previous: Option<([f64; 9], [f64; 9])> = None;
    run_expert_perturbed(env, placement, HORIZON, perturbation, |env, action| {
        if let Some((q, label)) = previous {
            pairs.push((executed_command(env, &q), label));
        }
        previous = Some((env.proprio(), *action));
        Ok(())
    })
    .unwrap();
    pairs
}

#[test]
fn a_perturbed_demo_executes_noisy_arm_commands_and_records_the_clean_ones() {
    let mut env = Kitchen::new(64).unwrap();
    let placement = env.placement(3).unwrap();
    let sigma = 0.1;
    // Arm commands neither saturated nor clipped to a joint's range: executed - recorded is the noise.
    let unclipped = |pairs: &[([f64; 9], [f64; 9])]| -> Vec<f64> {
        pairs.iter().flat_map(|(e, r)| (0..7).filter(|&i| r[i].abs() < 0.7 && e[i].abs() < 0.999).map(|i| e[i] - r[i]).collect::<Vec<_>>()).collect()
    };
    let noisy = executed_and_recorded(&mut env, &placement, Some(Perturbation { sigma, seed: 11 }));
    let arm = unclipped(&noisy);
    assert!(arm.len() > 100, "only {} unclipped arm commands", arm.len());
    let mean = arm.iter().sum::<f64>() / arm.len() as f64;
    let sd = (arm.iter().map(|d| (d - mean).powi(2)).sum::<f64>() / (arm.len() - 1) as f64).sqrt();
    assert!(mean.abs() < 0.03 && (sd - sigma).abs() < 0.025, "executed - recorded: mean {mean:.4}, sd {sd:.4} (sigma {sigma})");
    assert!(noisy.iter().all(|(e, r)| (7..9).all(|i| e[i].is_nan() || (e[i] - r[i]).abs() < 1e-9)), "the fingers are perturbed");
    // Without a perturbation the executed command is the recorded one.
    let clean = unclipped(&executed_and_recorded(&mut env, &placement, None));
    assert!(clean.len() > 100 && clean.iter().all(|g| g.abs() < 1e-6), "largest gap {:?}", clean.iter().cloned().fold(0.0, f64::max));
}

#[test]
fn success_needs_more_than_five_solved_steps_and_nothing_else_disturbed() {
    // Hand-made door trajectories over the 0.374 m line: 4 steps fail, 6 succeed.
    let solved = |door: &[f64]| door.iter().map(|d| *d > SUCCESS_OPENING).collect::<Vec<_>>();
    assert!((SUCCESS_OPENING - 0.374).abs() < 1e-12);
    assert!(!episode_success(solved(&[0.1, 0.3, 0.38, 0.4, 0.41, 0.42, 0.3])));
    assert!(episode_success(solved(&[0.1, 0.38, 0.4, 0.41, 0.42, 0.43, 0.44])));
    assert!(!episode_success(solved(&[0.38, 0.4, 0.41, 0.42, 0.43, 0.2])), "5 solved steps are not enough");
    // `solved` on the simulator: the door past the line, and nothing else moved.
    let mut env = Kitchen::new(64).unwrap();
    for (door, expected) in [(0.37, false), (0.38, true)] {
        env.reset(&Placement::nominal());
        env.data.qpos_mut()[19] = door;
        env.data.forward();
        assert_eq!(env.solved(), expected, "door at {door}");
    }
    env.reset(&Placement::nominal());
    env.data.qpos_mut()[19] = 0.42;
    env.data.qpos_mut()[22] = -0.4; // microwave opened by 0.4 rad, more than 15% of its 2.094 rad range
    env.data.forward();
    assert!(!env.solved(), "a disturbed microwave must fail the step");
    env.reset(&Placement::nominal());
    env.data.qpos_mut()[19] = 0.42;
    env.data.qpos_mut()[23] += 0.5; // kettle moved 0.5 m in x (more than 15% of 3 m)
    env.data.forward();
    assert!(!env.solved(), "a moved kettle must fail the step");
    // Stepping counts solved steps and marks the 6th as the success.
    env.reset(&Placement::nominal());
    for step in 1..=7 {
        env.data.qpos_mut()[19] = 0.43;
        env.data.qvel_mut()[19] = 0.0;
        env.step(&[0.0; 9]);
        assert_eq!(env.success(), step >= 6, "after {step} solved steps");
    }
    assert_eq!(env.success_step, Some(6));
}

fn pixels(img: &image::RgbImage) -> Vec<[f32; 3]> {
    img.pixels().map(|p| [p[0] as f32, p[1] as f32, p[2] as f32]).collect()
}

fn changed(a: &image::RgbImage, b: &image::RgbImage) -> Vec<bool> {
    pixels(a).iter().zip(pixels(b)).map(|(x, y)| (0..3).map(|c| (x[c] - y[c]).abs()).sum::<f32>() > 24.0).collect()
}

#[test]
fn shifts_change_the_pixels_they_should() {
    let mut env = Kitchen::new(96).unwrap();
    env.reset(&Placement::nominal());
    let baseline = Baseline::of(&env);
    let view = View::Left;
    let plain = env.render(view).unwrap();
    // The door's pixels, found independently of the shifts: paint the door geom magenta.
    let door_mask = egossl::eval::attention::fixture_mask(&mut env, view).unwrap();
    let n = door_mask.len();
    let door_pixels = door_mask.iter().filter(|&&m| m).count();
    assert!(door_pixels > n / 50, "the door covers only {door_pixels} of {n} pixels");
    let near_door: Vec<bool> = (0..n)
        .map(|i| {
            let (x, y) = ((i % 96) as i64, (i / 96) as i64);
            (-2..=2).any(|dy| (-2..=2).any(|dx| {
                let (u, v) = (x + dx, y + dy);
                (0..96).contains(&u) && (0..96).contains(&v) && door_mask[(v * 96 + u) as usize]
            }))
        })
        .collect();
    for shift in Shift::ALL.into_iter().filter(|s| *s != Shift::None) {
        shifts::apply(&mut env, &baseline, shift).unwrap();
        let img = env.render(view).unwrap();
        shifts::apply(&mut env, &baseline, Shift::None).unwrap();
        let diff = changed(&plain, &img);
        let total = diff.iter().filter(|&&d| d).count();
        if shift.is_texture() {
            let outside = diff.iter().zip(&near_door).filter(|(d, m)| **d && !**m).count();
            let inside = diff.iter().zip(&door_mask).filter(|(d, m)| **d && **m).count();
            assert!(inside > door_pixels / 4, "{shift:?}: only {inside} of {door_pixels} door pixels changed");
            assert!(outside < n / 200, "{shift:?}: {outside} pixels changed outside the door");
        } else if shift.distractor_level() > 0 {
            // Objects appear: some pixels, not the lighting's whole frame, and not on the door.
            let on_door = diff.iter().zip(&door_mask).filter(|(d, m)| **d && **m).count();
            assert!(total > 50 && total < n / 5 && on_door < door_pixels / 50, "{shift:?}: {total} pixels changed, {on_door} on the door");
        } else {
            assert!(total > n / 5, "{shift:?}: only {total} of {n} pixels changed");
        }
    }
    assert!(env.render(view).unwrap() == plain, "shifts did not restore the scene");
}

#[test]
fn bc_overfits_a_handful_of_frames() {
    tch::manual_seed(0);
    let x = Tensor::randn([24, 40], (tch::Kind::Float, tch::Device::Cpu));
    let targets: Vec<[f64; 9]> = (0..24).map(|i| std::array::from_fn(|j| ((i * 9 + j) as f64 * 0.37).sin() * 0.8)).collect();
    let y = rows(&targets);
    let policy = Policy::new(40, 0);
    let mut losses = Vec::new();
    policy.fit(&Inputs::Frozen(x), &y, 1500, 24, 1e-3, 1, |_, loss, _| {
        losses.push(loss);
        Ok(())
    })
    .unwrap();
    let (first, last) = (losses[0], *losses.last().unwrap());
    assert!(first > 0.2, "initial loss {first} (outputs start near zero: ~mean(y^2) = 0.32)");
    assert!(last < 0.01, "BC did not overfit 24 rows: loss {first} -> {last}");
}

#[test]
fn bc_fine_tuning_trains_a_copy_of_the_encoder_with_the_policy() {
    use egossl::encoder::{Encoder, Pooling};
    let model = egossl::models::ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..Default::default() };
    let encoder = Encoder::random(&model, tch::Device::Cpu, Pooling::Cls, 0).unwrap();
    let weights = |e: &Encoder| e.state_dict().into_iter().map(|(k, v)| (k, v.copy())).collect::<Vec<_>>();
    let before = weights(&encoder);
    tch::manual_seed(1);
    let images = Tensor::randn([16, 3, 32, 32], (tch::Kind::Float, tch::Device::Cpu));
    let proprio = Tensor::randn([16, 9], (tch::Kind::Float, tch::Device::Cpu));
    let targets: Vec<[f64; 9]> = (0..16).map(|i| std::array::from_fn(|j| ((i * 9 + j) as f64 * 0.37).sin() * 0.8)).collect();
    let y = rows(&targets);
    let run = |lr: f64| {
        let tuned = encoder.try_clone().unwrap();
        let inputs = Inputs::Finetune { encoder: &tuned, images: images.shallow_clone(), proprio: proprio.shallow_clone(), lr };
        let policy = Policy::new(inputs.width(), 0);
        assert_eq!(inputs.width(), 192 + 9);
        let mut losses = Vec::new();
        policy.fit(&inputs, &y, 300, 16, 1e-3, 1, |_, loss, _| {
            losses.push(loss);
            Ok(())
        })
        .unwrap();
        let moved = before.iter().zip(weights(&tuned)).map(|((_, a), (_, b))| (a - b).abs().max().double_value(&[])).fold(0.0, f64::max);
        (losses[0], *losses.last().unwrap(), moved)
    };
    let (first, last, moved) = run(1e-4);
    assert!(moved > 1e-3, "the encoder did not train: max weight change {moved}");
    assert!(last < 0.3 * first, "fine-tuned BC did not fit 16 rows: {first} -> {last}");
    let (_, _, still) = run(0.0);
    assert_eq!(still, 0.0, "encoder lr 0 must leave the encoder as it was");
    // The original encoder is untouched by either run.
    assert!(before.iter().zip(weights(&encoder)).all(|((_, a), (_, b))| a.equal(&b)));
}

fn run(enc: &str, seed: u64, shift: Shift, eval_view: Option<View>, outcomes: &[bool]) -> RunResult {
    // Each episode's maximum opening depends on the condition, as a real shift's frames would make it.
    let opening = |i: usize| i as f64 * 1e-3 + shift.name().len() as f64 * 1e-2 + eval_view.map_or(0.0, |v| v.name().len() as f64 * 0.1);
    let episodes = outcomes.iter().enumerate().map(|(i, &success)| EpisodeRecord { start: 20_000 + i as u64, success, steps: 50, success_step: None, max_progress: opening(i) }).collect();
    let evaluations = vec![Evaluation { step: 1000, train_loss: 0.1, val_action_error: 0.1, val_successes: 3, val_episodes: 4 }];
    RunResult { encoder: enc.into(), pretrain_seed: None, random_init: enc.contains("random"), task: egossl::eval::kitchen::task::Task::SdoorOpen, seed, demos: 5, view: View::Left, shift, eval_view, chosen_step: 1000, episodes, evaluations }
}

fn outcomes(k: usize, n: usize) -> Vec<bool> {
    (0..n).map(|i| i < k).collect()
}

#[test]
fn figure2_counts_episodes_and_says_what_they_are_drawn_from() {
    use egossl::eval::stats::Method;
    let results = vec![
        run("dino", 0, Shift::None, None, &outcomes(2, 10)),
        run("dino", 0, Shift::Wood, None, &outcomes(0, 5)),
        run("dino", 0, Shift::None, Some(View::Front), &outcomes(5, 5)),
        run("mae", 0, Shift::None, None, &outcomes(1, 5)),
        run("mae", 1, Shift::None, None, &outcomes(1, 5)),
    ];
    let table = figure2(&results, &[Shift::None, Shift::Wood]);
    let dino = &table[0].1;
    // One run, one policy seed, one condition, each start once: Wilson on its k/n, and the viewpoint run left out.
    let none = dino[0].1.unwrap();
    assert_eq!((none.k, none.n, none.starts, none.method), (2, 10, 10, Method::Wilson));
    // Wilson 95% for 2/10 by hand: centre (0.2 + 1.96^2/20) / (1 + 1.96^2/10) = 0.28326,
    // half-width 1.96 / 1.38415 x sqrt(0.016 + 1.96^2/400) = 0.22658 -> (0.0567, 0.5098).
    assert!((none.lo - 0.0567).abs() < 5e-4 && (none.hi - 0.5098).abs() < 5e-4, "{none:?}");
    assert_eq!(dino[2].0, "all_shifts");
    let md = markdown_table(&table);
    assert!(md.contains("| dino | 2/10 from 10 starts (20.0%, 5.7–51.0) | 0/5 from 5 starts (0.0%, 0.0–43.4) | 0/5 from 5 starts (0.0%, 0.0–43.4) |"), "{md}");
    // Two policy seeds on the same 5 starts: a pooled cell, so a cluster bootstrap, counted as 5 starts x 2 seeds.
    let mae = table[1].1[0].1.unwrap();
    assert_eq!((mae.k, mae.n, mae.starts, mae.seeds, mae.method), (2, 10, 5, 2, Method::ClusterBootstrap));
    assert!(md.contains("| mae | 2/10 from 5 starts × 2 policy seeds (20.0%,"), "{md}");
    assert!(md.contains("| — |"), "a row without shifted episodes prints a dash: {md}");
}

#[test]
fn figure3_and_the_viewpoint_table_pool_their_conditions() {
    use egossl::eval::report::{figure3, viewpoint};
    let results = vec![
        run("dino", 0, Shift::None, None, &outcomes(3, 4)),
        run("dino", 0, Shift::Wood, None, &outcomes(1, 4)),
        run("dino", 0, Shift::None, Some(View::Front), &outcomes(1, 4)),
        run("dino", 0, Shift::None, Some(View::Right), &outcomes(2, 4)),
        run("dino_fixture_head1", 0, Shift::None, None, &outcomes(4, 4)),
        run("dino_fixture_head1", 0, Shift::Wood, None, &outcomes(2, 4)),
        run("dino_random_head2", 0, Shift::None, None, &outcomes(0, 4)),
        run("dino_random_head2", 0, Shift::Wood, None, &outcomes(1, 4)),
        run("mae", 0, Shift::None, None, &outcomes(4, 4)),
        run("mae", 0, Shift::Wood, None, &outcomes(4, 4)),
    ];
    let fig3 = figure3(&results, &[Shift::None, Shift::Wood]);
    let rows: Vec<(&str, Vec<usize>)> = fig3.iter().map(|(e, c)| (e.as_str(), c.iter().map(|c| c.1.unwrap().k).collect())).collect();
    assert_eq!(rows, vec![("dino", vec![3, 1]), ("dino_fixture_head1", vec![4, 2]), ("dino_random_head2", vec![0, 1])]);
    assert_eq!(fig3[0].1.iter().map(|c| c.0.as_str()).collect::<Vec<_>>(), ["none", "all_shifts"]);
    let views = viewpoint(&results);
    assert_eq!(views.len(), 1, "only dino has viewpoint runs");
    let cols: Vec<(&str, usize, usize)> = views[0].1.iter().map(|c| (c.0.as_str(), c.1.unwrap().k, c.1.unwrap().n)).collect();
    assert_eq!(cols, [("same_view", 3, 4), ("to_front", 1, 4), ("to_right", 2, 4), ("other_views", 3, 8)]);
    // Masked variants stay out of Figure 2.
    assert_eq!(figure2(&results, &[Shift::None]).iter().map(|r| r.0.as_str()).collect::<Vec<_>>(), ["dino", "mae"]);
}

/// The 2.5% and 97.5% quantiles of Binomial(n, p) / n, from its CDF summed here.
fn binomial_quantiles(n: u64, p: f64) -> (f64, f64) {
    let choose = |n: u64, k: u64| (0..k).fold(1.0, |c, i| c * (n - i) as f64 / (i + 1) as f64);
    let mut cdf = 0.0;
    let (mut lo, mut hi) = (None, None);
    for k in 0..=n {
        cdf += choose(n, k) * p.powi(k as i32) * (1.0 - p).powi((n - k) as i32);
        if lo.is_none() && cdf >= 0.025 {
            lo = Some(k);
        }
        if hi.is_none() && cdf >= 0.975 {
            hi = Some(k);
        }
    }
    (lo.unwrap() as f64 / n as f64, hi.unwrap() as f64 / n as f64)
}

#[test]
fn twenty_starts_copied_over_seven_shifts_have_the_interval_of_the_twenty() {
    use egossl::eval::report::rate;
    use egossl::eval::stats::wilson;
    let twenty = outcomes(19, 20);
    let shifts = [Shift::Darker, Shift::Brighter, Shift::CastLeft, Shift::CastRight, Shift::Wood, Shift::Metal, Shift::Tile];
    let copied: Vec<RunResult> = shifts.iter().map(|&s| run("state", 0, s, None, &twenty)).collect();
    let single = vec![run("state", 0, Shift::Wood, None, &twenty)];
    let pooled = rate(&copied, "state", &|r| r.shift != Shift::None).unwrap();
    let alone = rate(&single, "state", &|_| true).unwrap();
    assert_eq!((pooled.k, pooled.n, pooled.starts), (133, 140, 20));
    // Resampling 20 starts of 19/20 is Binomial(20, 0.95) / 20 (its 2.5% and 97.5% points, summed
    // from its CDF above, are 17/20 and 20/20): the variance of 20 episodes, not of 140.
    assert_eq!(binomial_quantiles(20, 0.95), (0.85, 1.0));
    let samples = egossl::eval::stats::bootstrap_rates(&egossl::eval::report::nested(&copied, "state", &|r| r.shift != Shift::None), 4000);
    let var = samples.iter().map(|s| (s - 0.95).powi(2)).sum::<f64>() / samples.len() as f64;
    assert!((var / (0.95 * 0.05 / 20.0) - 1.0).abs() < 0.1, "bootstrap variance {var}");
    // So the pooled cell has the interval of the 20 alone (Wilson 19/20: 76.4–99.1, by hand in
    // figure2's test formula), not the 90.0–97.6 of 140 independent episodes.
    let (wlo, whi) = wilson(19, 20);
    assert!((wlo - 0.7639).abs() < 5e-4 && (whi - 0.9911).abs() < 5e-4);
    assert!((pooled.lo - alone.lo).abs() < 0.02 && (pooled.hi - alone.hi).abs() < 0.01, "{pooled:?} vs the 20 alone {alone:?}");
    let (nlo, nhi) = wilson(133, 140);
    assert!(pooled.hi - pooled.lo > 1.8 * (nhi - nlo), "{pooled:?} is as narrow as 140 independent episodes");
}

#[test]
fn the_cluster_bootstrap_of_a_two_level_design_has_the_variance_computed_by_hand() {
    use egossl::eval::stats::{bootstrap_rates, rate, Nested};
    // 3 pretraining runs x 1 policy seed x 20 starts, run rates 10/20, 15/20, 20/20.
    let mut nested = Nested::new();
    for (run, k) in [(0u64, 10u64), (1, 15), (2, 20)] {
        let starts = nested.entry(run).or_default().entry(0).or_default();
        for t in 0..20u64 {
            starts.insert(t, vec![t < k]);
        }
    }
    // Two-stage bootstrap with equal sizes: Var = (1/R) [ (1/R) sum (p_r - p)^2 + (1/R) sum p_r (1 - p_r) / n ]
    // = (1/3) [ (0.0625 + 0 + 0.0625) / 3 + (0.25 + 0.1875 + 0) / 3 / 20 ] = 0.0163194; sd 0.12775.
    let sd_by_hand = 0.0163194f64.sqrt();
    let samples = bootstrap_rates(&nested, 20000);
    let mean = samples.iter().sum::<f64>() / samples.len() as f64;
    let sd = (samples.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / samples.len() as f64).sqrt();
    assert!((mean - 0.75).abs() < 0.005 && (sd / sd_by_hand - 1.0).abs() < 0.03, "mean {mean}, sd {sd} vs {sd_by_hand}");
    // The rate's interval is Wilson at p(1-p) / Var = 0.1875 / 0.0163194 = 11.49 effective episodes:
    // centre (0.75 + 3.8415/22.98) / (1 + 3.8415/11.49) = 0.6873, half-width
    // 1.96 / 1.3343 x sqrt(0.1875/11.49 + 3.8415/528.1) = 0.2264 -> (0.4617, 0.9130).
    let r = rate(&nested).unwrap();
    assert_eq!((r.k, r.n, r.starts, r.runs), (45, 60, 20, 3));
    assert!((r.lo - 0.4617).abs() < 0.02 && (r.hi - 0.9130).abs() < 0.015, "{r:?}");
    let mut one = Nested::new();
    let starts = one.entry(0).or_default().entry(0).or_default();
    for t in 0..60u64 {
        starts.insert(t, vec![t < 45]);
    }
    let r1 = rate(&one).unwrap();
    assert!(r.hi - r.lo > 1.5 * (r1.hi - r1.lo), "{r:?} vs {r1:?}");
}

#[test]
fn the_paired_bootstrap_pairs_on_starts_and_resamples_each_row_s_runs() {
    use egossl::eval::stats::{paired_bootstrap, Nested};
    let nested = |runs: &[Vec<bool>]| -> Nested {
        let mut n = Nested::new();
        for (r, o) in runs.iter().enumerate() {
            let starts = n.entry(r as u64).or_default().entry(0).or_default();
            for (t, x) in o.iter().enumerate() {
                starts.insert(t as u64, vec![*x]);
            }
        }
        n
    };
    // a wins every start b loses: 1 in every resample.
    let p = paired_bootstrap(&nested(&[vec![true; 20]]), &nested(&[vec![false; 20]]), 500).unwrap();
    assert_eq!((p.diff, p.lo, p.hi, p.starts, p.runs), (1.0, 1.0, 1.0, 20, (1, 1)));
    // Equal outcomes on every start: 0 with no spread.
    let same = nested(&[vec![true, false, true]]);
    let p = paired_bootstrap(&same, &same, 500).unwrap();
    assert_eq!((p.diff, p.lo, p.hi), (0.0, 0.0, 0.0));
    assert!(!p.separates());
    // 10 starts a-only and 10 b-only: mean 0, a wide interval.
    let half = |first: bool| (0..20).map(|i| (i < 10) == first).collect::<Vec<_>>();
    let p = paired_bootstrap(&nested(&[half(true)]), &nested(&[half(false)]), 2000).unwrap();
    assert!(p.diff == 0.0 && p.lo < -0.2 && p.hi > 0.2 && !p.separates(), "{p:?}");
    // a's three pretraining runs disagree (20/20, 10/20, 0/20) where b's one run is 5/20 everywhere: the
    // mean difference is +25 points, but the runs' spread puts zero inside the interval.
    let b = nested(&[outcomes(5, 20)]);
    let a_one = nested(&[outcomes(15, 20)]);
    let a_three = nested(&[vec![true; 20], outcomes(10, 20), vec![false; 20]]);
    let (one, three) = (paired_bootstrap(&a_one, &b, 2000).unwrap(), paired_bootstrap(&a_three, &b, 2000).unwrap());
    assert!((one.diff - 0.5).abs() < 1e-9 && one.separates(), "{one:?}");
    assert!((three.diff - 0.25).abs() < 1e-9 && !three.separates() && three.runs == (3, 1), "{three:?}");
}

/// Results of a grid that passes every condition of the instrument check: two views, 50 starts each.
fn calibrated(state: usize, blind: usize, privileged: usize, random: usize) -> Vec<RunResult> {
    let mut results = Vec::new();
    for view in [View::Left, View::Right] {
        let at = |mut r: RunResult| {
            r.view = view;
            r
        };
        results.push(at(run("state", 0, Shift::None, None, &outcomes(state, 50))));
        results.push(at(run("blind", 0, Shift::None, None, &outcomes(blind, 50))));
        results.push(at(run("privileged", 0, Shift::None, None, &outcomes(privileged, 50))));
        results.push(at(run("privileged", 0, Shift::Wood, None, &outcomes(privileged / 3, 20))));
        results.push(at(run("random_vit", 0, Shift::None, None, &outcomes(random, 50))));
        results.push(at(run("dino", 0, Shift::None, None, &outcomes(30, 50))));
        results.push(at(run("dino", 0, Shift::Wood, None, &outcomes(20, 20))));
        results.push(at(run("mae", 0, Shift::None, None, &outcomes(30, 50))));
        results.push(at(run("mae", 0, Shift::Wood, None, &outcomes(2, 20))));
    }
    results
}

#[test]
fn the_instrument_check_fails_where_the_probe_cannot_rank_encoders() {
    use egossl::eval::report::{instrument_check, summary};
    let failed = |results: &[RunResult]| -> Vec<String> { instrument_check(results).1.into_iter().filter(|c| !c.0).map(|c| c.1).collect() };
    let good = calibrated(48, 10, 45, 20);
    assert!(failed(&good).is_empty(), "{:?}", failed(&good));
    let text = summary(&good);
    assert!(text.starts_with("**Instrument check: passed"), "{text}");
    assert!(text.contains("**dino** leads") && text.contains("outside the noise"), "{text}");
    // state under 90% (44/50) in both cells: each cell named.
    let f = failed(&calibrated(44, 10, 40, 20));
    assert!(f.iter().any(|m| m.contains("5 demos, left view") && m.contains("44/50")) && f.iter().any(|m| m.contains("right view")), "{f:?}");
    // blind 25 points under state: the task does not need vision.
    let f = failed(&calibrated(48, 35, 45, 20));
    assert!(f.len() == 1 && f[0].contains("`blind`") && f[0].contains("need vision"), "{f:?}");
    // privileged 14 points under state: not the pixel ceiling.
    let f = failed(&calibrated(48, 10, 41, 20));
    assert!(f.iter().all(|m| m.contains("pixel path")) && f.len() == 2, "{f:?}");
    // privileged no better than a random-init ViT: fails even when both are near state.
    let f = failed(&calibrated(48, 10, 45, 45));
    assert!(f.len() == 1 && f[0].contains("random_vit") && f[0].contains("knows nothing"), "{f:?}");
    // Fewer than 50 distinct starts per cell cannot check the ceiling (9/10 does not pass).
    let few: Vec<RunResult> = calibrated(48, 10, 45, 20).into_iter().map(|mut r| { r.episodes.truncate(10); r }).collect();
    assert!(failed(&few).iter().any(|m| m.contains("too few distinct starts")), "{:?}", failed(&few));
    // A broken view: privileged fails on the right view only, and the check names that cell.
    let mut broken = calibrated(48, 10, 45, 20);
    for r in broken.iter_mut().filter(|r| r.encoder == "privileged" && r.view == View::Right) {
        r.episodes.iter_mut().for_each(|e| e.success = false);
    }
    let f = failed(&broken);
    assert!(f.iter().any(|m| m.contains("5 demos, right view") && m.contains("pixel path")) && !f.iter().any(|m| m.contains("left view")), "{f:?}");
    assert!(summary(&broken).starts_with("**Instrument check: failed") && summary(&broken).contains("right view"), "{}", summary(&broken));
    // A shift that changes nothing: every frame-reading row's `wood` episode equals its unshifted one on the same start.
    let mut no_op = calibrated(48, 10, 45, 20);
    let unshifted: Vec<RunResult> = no_op.iter().filter(|r| r.shift == Shift::None).cloned().collect();
    for r in no_op.iter_mut().filter(|r| r.shift == Shift::Wood) {
        let twin = unshifted.iter().find(|u| u.encoder == r.encoder && u.view == r.view).unwrap();
        r.episodes = twin.episodes[..r.episodes.len()].to_vec();
    }
    let f = failed(&no_op);
    assert!(f.iter().any(|m| m.contains("shift `wood` changes nothing")), "{f:?}");
}

#[test]
fn two_cell_seeds_diverge_and_an_evaluation_clone_does_not_move_a_cell_s_stream() {
    let x = Tensor::from_slice(&(0..24 * 12).map(|i| ((i * 7919) % 97) as f32 / 97.0).collect::<Vec<_>>()).view([24, 12]);
    let targets: Vec<[f64; 9]> = (0..24).map(|i| std::array::from_fn(|j| ((i * 9 + j) as f64 * 0.37).sin() * 0.8)).collect();
    let y = rows(&targets);
    // eval_every = 5 < bc_steps = 20: the callback clones the policy (as an evaluation does) every 5 steps.
    let losses = |seed: u64, clone_every: usize| {
        let policy = Policy::new(12, seed);
        let mut out = Vec::new();
        policy
            .fit(&Inputs::Frozen(x.shallow_clone()), &y, 20, 8, 1e-3, seed, |step, loss, p| {
                if clone_every > 0 && step % clone_every == 0 {
                    let _copy = p.try_clone()?;
                    tch::manual_seed(0);
                }
                out.push(loss);
                Ok(())
            })
            .unwrap();
        out
    };
    let (a, b) = (losses(1, 5), losses(2, 5));
    assert!(a[5..].iter().zip(&b[5..]).all(|(x, y)| x != y), "seeds 1 and 2 share losses after the first evaluation: {a:?} {b:?}");
    assert_eq!(losses(1, 5), losses(1, 0), "cloning (and torch's global seed) changed a cell's minibatches");
    // The initial policy is a function of its seed alone, whatever torch's global generator holds.
    let weights = |global: i64| {
        tch::manual_seed(global);
        let p = Policy::new(12, 3);
        let out = p.forward(&x, false);
        Vec::<f32>::try_from(out.flatten(0, -1)).unwrap()
    };
    assert_eq!(weights(5), weights(6), "Policy::new drew from torch's global generator");
}

#[test]
fn attention_top_mass_and_door_mass_follow_their_definitions() {
    use egossl::eval::attention::{mass_on, top_mass_mask};
    // One head over 2 x 2 pixels: 0.5, 0.3, 0.15, 0.05.
    let maps = Tensor::from_slice(&[0.5f32, 0.3, 0.15, 0.05]).view([1, 2, 2]);
    // 60% of the mass needs the two largest pixels (0.5 alone is < 0.6).
    let keep = Vec::<f32>::try_from(top_mass_mask(&maps, 0.6).flatten(0, -1)).unwrap();
    assert_eq!(keep, [1.0, 1.0, 0.0, 0.0]);
    let keep = Vec::<f32>::try_from(top_mass_mask(&maps, 0.9).flatten(0, -1)).unwrap();
    assert_eq!(keep, [1.0, 1.0, 1.0, 0.0]);
    let on = mass_on(&maps, &[false, true, true, false]);
    assert!((on[0] - 0.45).abs() < 1e-6, "{on:?}");
}

#[test]
fn cached_demos_keep_exact_frames_and_a_corrupt_one_is_recorded_again() {
    use egossl::eval::demos::{demo_dir, Demo};
    use egossl::eval::kitchen::expert::record;
    let dir = tempfile::tempdir().unwrap();
    let mut env = Kitchen::new(64).unwrap();
    let fetch = |env: &mut Kitchen| Demo::fetch(dir.path(), 7, env.task, &[View::Front], HORIZON, || record(env, 7, &[View::Front], HORIZON)).unwrap();
    let (first, recorded) = fetch(&mut env);
    assert!(recorded, "an empty cache records the demo");
    assert!(first.episode.success);
    assert_eq!(first.frames[0].1.len(), first.actions.len());
    assert_eq!(first.states.len(), first.actions.len());
    let loaded = Demo::load(&demo_dir(dir.path(), 7)).unwrap();
    let max_diff = loaded.actions.iter().zip(&first.actions).flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs())).fold(0.0, f64::max);
    assert!(max_diff < 1e-6, "actions changed on disk by {max_diff}");
    // Lossless: the frame BC trains on is the frame the renderer gave, pixel for pixel.
    assert!(loaded.frames[0].1 == first.frames[0].1, "stored frames differ from the rendered ones");
    // The door opening in the task state follows the episode.
    assert!(loaded.states.last().unwrap()[3] > 0.3 && loaded.states[0][3].abs() < 1e-3);
    assert!(!fetch(&mut env).1, "an intact cached demo is read back, not recorded again");
    std::fs::write(demo_dir(dir.path(), 7).join("front").join("003.png"), b"not a png").unwrap();
    let (again, recorded) = fetch(&mut env);
    assert!(recorded, "the corrupt demo was not re-recorded");
    assert_eq!(again.actions.len(), first.actions.len());
    assert!(Demo::load(&demo_dir(dir.path(), 7)).is_ok());
}

#[test]
fn eval_overrides_out_of_range_are_errors_naming_the_field() {
    for (flag, value, field) in [("--episodes", "0", "episodes"), ("--shift-episodes", "0", "shift_episodes"), ("--bc-steps", "0", "bc_steps"), ("--val-episodes", "0", "val_episodes")] {
        let dir = tempfile::tempdir().unwrap();
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_egossl"))
            .args(["eval", "--controls", "blind", "--out", dir.path().to_str().unwrap(), "--demos", dir.path().join("demos").to_str().unwrap(), flag, value])
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && stderr.contains(&format!("protocol field `{field}`")), "{flag} {value}: {stderr}");
        assert!(!stderr.contains("panicked"), "{stderr}");
        assert!(!dir.path().join("demos").exists(), "{flag} {value}: demos were recorded before the check");
    }
}

#[test]
fn the_state_control_gets_near_the_calibration_ceiling_on_a_small_grid() {
    use egossl::eval::bc::{Control, Representation};
    use egossl::eval::protocol::{run, Protocol};
    // The quick protocol's BC (100 demos, 10000 steps), unshifted only: `state` never renders, so this is physics and a small MLP.
    let p = Protocol { shifts: vec![Shift::None], ..Protocol::quick() };
    let dir = tempfile::tempdir().unwrap();
    let reps = vec![egossl::eval::protocol::Entry::single("state", Representation::Control(Control::State))];
    let results = run(&reps, &p, &dir.path().join("demos"), &dir.path().join("eval"), 2, false, egossl::eval::DEFAULT_LEASE).unwrap().runs;
    let k: usize = results.iter().map(|r| r.successes()).sum();
    let n: usize = results.iter().map(|r| r.episodes.len()).sum();
    assert_eq!(n, 100);
    // The instrument check's ceiling: at least 90% with no shift (98/100 with this seed).
    assert!(k >= 90, "the state oracle reached only {k}/{n}: the probe's behaviour cloning falls short of the ceiling");
}

#[test]
fn clustered_visual_meshes_keep_their_shape_with_far_fewer_triangles() {
    use egossl::eval::kitchen::meshes::{cluster, read_stl, CELLS};
    let scene = egossl::eval::kitchen::scene_xml().unwrap();
    let stl = scene.parent().unwrap().join("../franka_assets/meshes/visual/link0.stl");
    let triangles = read_stl(&stl).unwrap();
    let (verts, faces) = cluster(&triangles, CELLS);
    assert!(triangles.len() > 10_000, "{} triangles in link0", triangles.len());
    assert!(faces.len() / 3 * 4 < triangles.len(), "{} -> {} triangles", triangles.len(), faces.len() / 3);
    assert!(faces.iter().all(|&f| f >= 0 && (f as usize) < verts.len() / 3));
    // The bounding box moves by less than one grid cell on every side.
    let bbox = |pts: &mut dyn Iterator<Item = [f32; 3]>| {
        pts.fold(([f32::MAX; 3], [f32::MIN; 3]), |(lo, hi), p| (std::array::from_fn(|a| lo[a].min(p[a])), std::array::from_fn(|a| hi[a].max(p[a]))))
    };
    let (lo0, hi0) = bbox(&mut triangles.iter().flat_map(|t| [[t[0], t[1], t[2]], [t[3], t[4], t[5]], [t[6], t[7], t[8]]]));
    let (lo1, hi1) = bbox(&mut verts.chunks(3).map(|v| [v[0], v[1], v[2]]));
    let cell = (0..3).map(|a| hi0[a] - lo0[a]).fold(0.0f32, f32::max) / CELLS;
    for a in 0..3 {
        assert!((lo0[a] - lo1[a]).abs() <= cell && (hi0[a] - hi1[a]).abs() <= cell, "axis {a}: {lo0:?}..{hi0:?} vs {lo1:?}..{hi1:?}");
    }
    // A single triangle much larger than a cell survives unchanged.
    let (v, f) = cluster(&[[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]], CELLS);
    assert_eq!((v.len(), f), (9, vec![0, 1, 2]));
}

/// Every task's episode from one run of the pool (all tasks sharing lock-step
/// forwards) and from runs of one task each (the task alone in its worker).
fn lock_step_and_alone(rep: &egossl::eval::bc::Representation, policy: &Policy, tasks: &[egossl::eval::rollouts::Rollout], horizon: usize, image_size: usize) -> (Vec<egossl::eval::demos::Episode>, Vec<egossl::eval::demos::Episode>) {
    use egossl::eval::rollouts::RolloutPool;
    std::thread::scope(|scope| {
        let shared = RolloutPool::start(scope, 2, 3, image_size).unwrap();
        let together = shared.run(rep, policy, tasks.to_vec(), horizon).unwrap();
        let single = RolloutPool::start(scope, 1, 3, image_size).unwrap();
        let alone = tasks.iter().map(|t| single.run(rep, policy, vec![*t], horizon).unwrap().remove(0)).collect();
        (together, alone)
    })
}

fn assert_same_episodes(together: &[egossl::eval::demos::Episode], alone: &[egossl::eval::demos::Episode]) {
    for (i, (a, b)) in together.iter().zip(alone).enumerate() {
        assert_eq!((a.success, a.steps, a.success_step), (b.success, b.steps, b.success_step), "task {i}: lock-step {a:?} vs alone {b:?}");
        assert_eq!(a.max_progress.to_bits(), b.max_progress.to_bits(), "task {i}: the door moved differently in lock-step ({} vs {})", a.max_progress, b.max_progress);
    }
}

#[test]
fn lock_step_rollouts_give_each_task_the_episode_it_gets_alone() {
    use egossl::eval::bc::{training_rows, Control, Representation};
    use egossl::eval::protocol::DemoSet;
    use egossl::eval::rollouts::Rollout;
    const SDOOR: egossl::eval::kitchen::task::Task = egossl::eval::kitchen::task::Task::SdoorOpen;
    let dir = tempfile::tempdir().unwrap();
    let mut env = Kitchen::new(64).unwrap();
    let demos = DemoSet::collect(&mut env, dir.path(), &[View::Left], HORIZON, 30, 0).unwrap();
    let trained = |rep: &Representation| {
        let (x, y) = training_rows(rep, &demos.train, View::Left);
        let policy = Policy::new(x.size()[1], 0);
        policy.fit(&Inputs::Frozen(x), &y, 3000, 32, 1e-3, 0, |_, _, _| Ok(())).unwrap();
        policy
    };
    let distinct = |episodes: &[egossl::eval::demos::Episode]| episodes.iter().map(|e| (e.steps, e.max_progress.to_bits())).collect::<std::collections::BTreeSet<_>>().len();
    // Briefly trained policies succeed at different steps, so lanes finish and take new tasks
    // mid-run (2 workers x 3 lanes); with `pixels` the lanes render, and neighbouring lanes hold
    // other shifts and views, which a lane's next task must not inherit.
    let state = Representation::Control(Control::State);
    let tasks: Vec<Rollout> = (0..10).map(|e| Rollout { task: SDOOR, shift: Shift::None, view: View::Left, seed: 30_000 + e }).collect();
    let (together, alone) = lock_step_and_alone(&state, &trained(&state), &tasks, HORIZON, 64);
    let ends: std::collections::BTreeSet<usize> = together.iter().map(|e| e.steps).collect();
    assert!(ends.len() >= 3, "episodes ended at steps {ends:?}: too few distinct ends to exercise lanes refilling mid-run");
    assert_same_episodes(&together, &alone);

    let pixels = Representation::Control(Control::Pixels);
    let scenes = [Shift::None, Shift::Darker, Shift::None, Shift::Tile, Shift::None, Shift::Brighter, Shift::None, Shift::Wood];
    let mut tasks: Vec<Rollout> = scenes.iter().enumerate().map(|(e, &shift)| Rollout { task: SDOOR, shift, view: View::Left, seed: 31_000 + e as u64 }).collect();
    tasks.insert(3, Rollout { task: SDOOR, shift: Shift::None, view: View::Right, seed: 31_100 });
    let (together, alone) = lock_step_and_alone(&pixels, &trained(&pixels), &tasks, HORIZON, 64);
    assert!(distinct(&together) >= 4, "{together:?}: episodes too alike for the test to see a mix-up");
    assert_same_episodes(&together, &alone);
}

#[test]
fn the_closed_loop_budget_times_every_part_inside_the_workers_time() {
    use egossl::eval::bc::Representation;
    use egossl::eval::rollouts::{Part, Rollout, RolloutPool};
    // An encoder row renders, preprocesses, runs the forward, the policy and physics: every part must be timed,
    // and the parts can only add up to less than the worker loops' own time (a pool's budget is its own:
    // other tests' pools running beside it do not count in it).
    let model = egossl::models::ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..Default::default() };
    let encoder = egossl::encoder::Encoder::random(&model, tch::Device::Cpu, egossl::encoder::Pooling::Cls, 0).unwrap();
    let rep = Representation::Encoder(encoder);
    let mut env = Kitchen::new(32).unwrap();
    let frame = env.render(View::Left).unwrap();
    let policy = Policy::new(rep.features(std::slice::from_ref(&frame), &[env.task_state()]).size()[1] + 9, 0);
    let tasks: Vec<Rollout> = (0..3).map(|e| Rollout { task: egossl::eval::kitchen::task::Task::SdoorOpen, shift: Shift::None, view: View::Left, seed: 32_000 + e }).collect();
    let (done, budget) = std::thread::scope(|scope| {
        let pool = RolloutPool::start(scope, 1, 2, 32).unwrap();
        (pool.run(&rep, &policy, tasks, 5).unwrap(), pool.budget())
    });
    assert_eq!(done.iter().map(|e| e.steps).sum::<usize>(), 15);
    for part in Part::ALL {
        assert!(budget.parts[part as usize] > 0.0, "{} was never timed: {budget:?}", part.name());
    }
    assert!(budget.parts.iter().sum::<f64>() <= budget.work, "the parts exceed the workers' time: {budget:?}");
}

#[test]
fn an_encoder_row_does_not_depend_on_its_batch_mates_at_a_fixed_batch_shape() {
    // What lock-step rollouts rely on: padded to a fixed number of rows, a frame's embedding is
    // the same whatever the other rows hold.
    let model = egossl::models::ModelConfig { arch: egossl::models::Arch::VitTiny, img_size: 32, ..Default::default() };
    let encoder = egossl::encoder::Encoder::random(&model, tch::Device::Cpu, egossl::encoder::Pooling::Cls, 0).unwrap();
    let frames: Vec<Tensor> = (0..3).map(|i| Tensor::from_slice(&(0..3 * 32 * 32).map(|p| (((p * 31 + i * 7) % 255) as f32 / 127.0) - 1.0).collect::<Vec<_>>()).view([3, 32, 32])).collect();
    let mixed = encoder.embed(&Tensor::stack(&[&frames[0], &frames[1], &frames[2]], 0));
    let padded = encoder.embed(&Tensor::stack(&[&frames[0], &frames[0], &frames[0]], 0));
    let row = |t: &Tensor, i: i64| Vec::<f32>::try_from(t.get(i)).unwrap();
    assert_ne!(row(&mixed, 0), row(&mixed, 1), "distinct frames embed alike: the comparison below would be empty");
    assert_eq!(row(&mixed, 0), row(&padded, 0), "a frame's embedding changed with its batch-mates");
    let policy = Policy::new(192, 2);
    let (a, b) = (policy.forward(&mixed, false), policy.forward(&padded, false));
    assert_eq!(row(&a, 0), row(&b, 0), "the policy's action for a row changed with its batch-mates");
}

#[test]
fn start_seeds_of_different_purposes_never_meet() {
    use egossl::eval::protocol::{start_seed, Purpose};
    use std::collections::HashMap;
    // Every purpose, policy seeds 0-1000 where a stream has them, indices 0-1000: all distinct.
    let mut seen: HashMap<u64, (Purpose, u64, u64)> = HashMap::new();
    let mut add = |purpose: Purpose, policy: u64, index: u64| {
        if let Some(other) = seen.insert(start_seed(purpose, policy, index), (purpose, policy, index)) {
            panic!("{purpose:?} {policy} {index} meets {other:?}");
        }
    };
    for index in 0..=1000 {
        for purpose in [Purpose::Demo, Purpose::HeldOutDemo, Purpose::Test, Purpose::Privileged] {
            add(purpose, 0, index);
        }
        for policy in 0..=1000 {
            add(Purpose::Validation, policy, index);
        }
    }
    assert_eq!(seen.len(), 4 * 1001 + 1001 * 1001);
}

#[test]
fn the_protocols_are_the_papers_grids() {
    use egossl::eval::protocol::Protocol;
    let r3m = Protocol::r3m();
    assert_eq!((r3m.seeds.as_slice(), r3m.demo_counts.as_slice(), r3m.views.as_slice()), (&[0, 1, 2][..], &[5, 10, 25][..], &[View::Left, View::Right][..]));
    assert_eq!((r3m.bc_steps, r3m.eval_every, r3m.val_episodes, r3m.episodes, r3m.shift_episodes), (20000, 1000, 50, 50, 20));
    assert!(r3m.viewpoint_views.is_empty() && !r3m.finetune);
    let paper = Protocol::by_name("seed_paper").unwrap();
    assert_eq!((paper.demo_counts.as_slice(), paper.views.as_slice(), paper.seeds.len()), (&[10][..], &[View::Left, View::Right][..], 3));
    assert!(Protocol::by_name("nope").unwrap_err().to_string().contains("seed_paper"));
}

#[test]
fn every_eval_model_and_encoder_file_is_fingerprinted_or_named_as_not_affecting_cells() {
    use egossl::eval::fingerprint::{CELL_SOURCES, ENVIRONMENT_SOURCES, NOT_FINGERPRINTED};
    let listed: Vec<&str> = ENVIRONMENT_SOURCES.iter().chain(CELL_SOURCES).map(|(p, _)| *p).chain(NOT_FINGERPRINTED.iter().copied()).collect();
    let mut folders = vec![std::path::PathBuf::from("eval"), "models".into(), "encoder".into()];
    let mut files = Vec::new();
    while let Some(dir) = folders.pop() {
        for entry in std::fs::read_dir(std::path::Path::new("src").join(&dir)).unwrap().flatten() {
            let rel = dir.join(entry.file_name());
            if entry.file_type().unwrap().is_dir() {
                folders.push(rel);
                continue;
            }
            let path = rel.to_string_lossy().into_owned();
            assert!(listed.contains(&path.as_str()), "src/{path} is neither fingerprinted nor listed in NOT_FINGERPRINTED");
            files.push(path);
        }
    }
    for path in NOT_FINGERPRINTED {
        assert!(files.contains(&path.to_string()), "NOT_FINGERPRINTED names src/{path}, which does not exist");
    }
    // The embedded text is the file's.
    for (path, text) in ENVIRONMENT_SOURCES.iter().chain(CELL_SOURCES) {
        assert_eq!(*text, std::fs::read_to_string(std::path::Path::new("src").join(path)).unwrap(), "{path}");
    }
}

#[test]
fn a_cell_is_reused_only_for_the_same_code_and_protocol() {
    use egossl::eval::bc::{Control, Representation};
    use egossl::eval::protocol::{run_keyed, Entry, Protocol};
    let dir = tempfile::tempdir().unwrap();
    let p = Protocol { demo_counts: vec![2], val_demos: 0, bc_steps: 10, eval_every: 10, val_episodes: 1, episodes: 2, shift_episodes: 1, shifts: vec![Shift::None], image_size: 32, ..Protocol::quick() };
    let reps = [Entry::single("state", Representation::Control(Control::State))];
    let (demos, out) = (dir.path().join("demos"), dir.path().join("eval"));
    let cell = out.join("cells/state__seed0__demos2__left.json");
    let run = |p: &Protocol, code: &str| run_keyed(&reps, p, &demos, &out, 1, false, egossl::eval::DEFAULT_LEASE, code).unwrap().runs;
    // Marks the saved cell, so a reuse shows as the mark in the results.
    let mark = || {
        let mut json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cell).unwrap()).unwrap();
        json["runs"][0]["chosen_step"] = serde_json::json!(12345);
        std::fs::write(&cell, serde_json::to_string(&json).unwrap()).unwrap();
    };
    assert_eq!(run(&p, "code-a")[0].chosen_step, 10);
    mark();
    assert_eq!(run(&p, "code-a")[0].chosen_step, 12345, "nothing changed: the cell is reused");
    assert_eq!(run(&p, "code-b")[0].chosen_step, 10, "another evaluation code: the cell is computed again");
    mark();
    let other = Protocol { lr: 5e-4, ..p.clone() };
    assert_eq!(run(&other, "code-b")[0].chosen_step, 10, "another protocol field: the cell is computed again");
}

#[test]
fn two_sources_of_one_run_get_distinct_rows_and_a_true_collision_is_an_error() {
    use egossl::eval::row_names;
    use std::path::PathBuf;
    let names = row_names(&[PathBuf::from("checkpoints/demo/ckpt/step-250"), PathBuf::from("checkpoints/demo/ckpt/step-500"), PathBuf::from("exports/other")]).unwrap();
    assert_eq!(names, ["demo@step-250", "demo@step-500", "other"]);
    let e = row_names(&[PathBuf::from("a/demo"), PathBuf::from("b/demo")]).unwrap_err().to_string();
    assert!(e.contains("a/demo") && e.contains("b/demo") && e.contains("`demo@latest`"), "{e}");
}

/// The five tasks' rules on hand-made trajectories: each task's joint set step
/// by step, `solved` read from the simulator, the episode judged by the
/// more-than-5 rule. Bands are computed here from robohive's goals and the
/// scene's joint ranges written out by hand (not read from egossl).
#[test]
fn every_task_succeeds_inside_its_band_for_six_steps_and_fails_for_four_or_past_it() {
    use egossl::eval::kitchen::task::Task;
    // (task, goal, joint range, a value past the band inside the range where the goal is not at its end)
    let cases = [
        (Task::SdoorOpen, 0.44, 0.44, None),
        (Task::LdoorOpen, -1.25, 1.57, Some(-1.55)),
        (Task::LightOn, -0.7, 0.7, None),
        (Task::Knob1On, -1.57, 1.57, None),
        (Task::MicroOpen, -1.25, 2.094, Some(-1.9)),
    ];
    let mut env = Kitchen::new(64).unwrap();
    for (task, goal, range, past) in cases {
        env.set_task(task).unwrap();
        assert_eq!(task.goal(), goal, "{task}: robohive's goal");
        let band_edge = goal - goal.signum() * 0.15 * range;
        let inside = goal - goal.signum() * 0.05 * range;
        let before = goal - goal.signum() * 0.3 * range;
        let judge = |env: &mut Kitchen, values: &[f64]| {
            env.reset(&Placement::nominal());
            let flags: Vec<bool> = values.iter().map(|&v| { env.set_task_joint(v); env.solved() }).collect();
            episode_success(flags)
        };
        assert!(!judge(&mut env, &[before; 10]), "{task}: {before} is short of the band");
        assert!(judge(&mut env, &[0.0, before, inside, inside, inside, inside, inside, inside]), "{task}: 6 steps at {inside} succeed");
        assert!(!judge(&mut env, &[0.0, before, inside, inside, inside, inside, before]), "{task}: 4 steps are not enough");
        assert!(judge(&mut env, &[goal; 6]), "{task}: the goal itself is solved (reachable inside the joint's range)");
        let just_inside = band_edge + goal.signum() * 0.01 * range;
        let just_outside = band_edge - goal.signum() * 0.01 * range;
        assert!(judge(&mut env, &[just_inside; 6]) && !judge(&mut env, &[just_outside; 6]), "{task}: the band ends at {band_edge}");
        if let Some(past) = past {
            assert!(!judge(&mut env, &[past; 8]), "{task}: opened past the band ({past}) is not solved");
        }
        // The state control reads this task's joint.
        env.set_task_joint(inside);
        assert_eq!(env.task_state()[3], inside, "{task}: task_state carries the task's joint");
    }
    // Solving one task with another object disturbed is not solved: the light on, the sliding door moved 0.1 m.
    env.set_task(Task::LightOn).unwrap();
    env.reset(&Placement::nominal());
    env.set_task_joint(-0.7);
    assert!(env.solved());
    let slide = env.joint_qpos("slide_cabinet").unwrap();
    env.data.qpos_mut()[slide] = 0.1;
    env.data.forward();
    assert!(!env.solved(), "the sliding door moved 0.1 m (> 15% of 0.44) while turning on the light");
}

/// The light switch's expert on a small seeded sample (docs/EVAL.md has the 100-start table for every task).
#[test]
fn the_light_expert_switches_the_light_on_from_seeded_starts() {
    let mut env = Kitchen::new(64).unwrap();
    env.set_task(egossl::eval::kitchen::task::Task::LightOn).unwrap();
    let mut wins = 0;
    for seed in 0..10 {
        let placement = env.placement(seed).unwrap();
        wins += run_expert(&mut env, &placement, HORIZON, |_, _| Ok(())).unwrap().success as usize;
    }
    assert!(wins >= 9, "the light expert succeeded on {wins} of 10 starts");
}

/// The `state` control's hand-to-handle vector: the kitchen moves with the
/// desk and the arm does not, so moving the desk by d moves the vector by
/// -d; moving the arm changes it and nothing else.
#[test]
fn the_state_control_reads_the_hand_relative_to_the_task_handle() {
    use egossl::eval::kitchen::task::Task;
    let mut env = Kitchen::new(32).unwrap();
    let d = [0.04, -0.03, 0.02];
    for task in Task::ALL {
        env.set_task(task).unwrap();
        env.reset(&Placement::nominal());
        let at_rest = env.task_state();
        env.reset(&Placement { desk_offset: d, arm_noise: [0.0; 9] });
        let moved = env.task_state();
        assert_eq!(moved[..3], d, "{task}: the desk offset comes first");
        assert_eq!(moved[3], at_rest[3], "{task}: then the task joint");
        for i in 0..3 {
            assert!((moved[4 + i] - (at_rest[4 + i] - d[i])).abs() < 1e-9, "{task}: hand minus handle moves by -d ({:?} then {:?})", &at_rest[4..], &moved[4..]);
        }
        let length = |s: &[f64]| s.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!((0.2..1.5).contains(&length(&at_rest[4..])), "{task}: the start pose is tens of cm from the handle ({:?})", &at_rest[4..]);
        env.step(&[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let stepped = env.task_state();
        assert_eq!(stepped[..3], moved[..3], "{task}: turning the shoulder does not move the desk");
        assert!((stepped[3] - moved[3]).abs() < 1e-3, "{task}: nor the task joint, beyond settling ({} then {})", moved[3], stepped[3]);
        assert!(length(&[stepped[4] - moved[4], stepped[5] - moved[5], stepped[6] - moved[6]]) > 0.01, "{task}: turning the shoulder moves the hand relative to the handle");
    }
}

/// The microwave's grasp-and-pull expert is a function of the state alone
/// (BC sees no phase): at every step of its episodes a fresh expert, built
/// at that state, chooses the same action as the one that has run since the
/// reset; and it opens the door on a small seeded sample (8 of the first 10
/// starts at the commit that made it so; docs/EVAL.md has the 100-start table).
#[test]
fn the_microwave_expert_acts_on_the_state_alone_and_opens_the_door() {
    use egossl::eval::kitchen::expert::Expert;
    let mut env = Kitchen::new(64).unwrap();
    env.set_task(egossl::eval::kitchen::task::Task::MicroOpen).unwrap();
    let mut wins = 0;
    for seed in 0..10 {
        let placement = env.placement(seed).unwrap();
        env.reset(&placement);
        let mut running = Expert::new(&env);
        let start_orientation = running.orientation();
        for step in 0..HORIZON {
            let action = running.act(&env);
            let mut fresh = Expert::new(&env);
            fresh.set_orientation(start_orientation);
            assert_eq!(fresh.act(&env), action, "seed {seed}, step {step}: the action depends on more than the state");
            env.step(&action);
            if env.success() {
                wins += 1;
                break;
            }
        }
    }
    assert!(wins >= 6, "the microwave expert succeeded on {wins} of 10 starts");
}

/// Distractors: hidden unless a distractor shift shows them, each level adds
/// objects, none overlaps the arm at its reset poses or a task's fixture, and
/// they are visual only (an expert's episode is the same with and without).
#[test]
fn distractors_show_by_level_stay_clear_of_the_arm_and_fixtures_and_change_no_physics() {
    use egossl::eval::kitchen::{DISTRACTORS, HIDDEN_GROUP, SHOWN_GROUP};
    use egossl::eval::kitchen::task::Task;
    let mut env = Kitchen::new(64).unwrap();
    let base = Baseline::of(&env);
    let shown = |env: &Kitchen| env.distractor_geoms.iter().filter(|&&g| env.model().geom_group()[g] == SHOWN_GROUP).count();
    assert!(env.distractor_geoms.iter().all(|&g| env.model().geom_group()[g] == HIDDEN_GROUP), "hidden at load");
    let counts: Vec<usize> = [Shift::CrackerBox, Shift::Medium, Shift::Hard].iter().map(|&s| { shifts::apply(&mut env, &base, s).unwrap(); shown(&env) }).collect();
    assert_eq!(counts, vec![1, 3, 6]);
    shifts::apply(&mut env, &base, Shift::Hard).unwrap();
    let hard = env.render(View::Left).unwrap();
    shifts::apply(&mut env, &base, Shift::None).unwrap();
    assert_eq!(shown(&env), 0);
    let plain = env.render(View::Left).unwrap();
    let changed = hard.pixels().zip(plain.pixels()).filter(|(a, b)| a != b).count();
    assert!(changed > 100, "the hard distractors change only {changed} pixels of the left view");
    // Clear of the arm (every robot geom at 20 reset poses) and of every task's fixture: their world-aligned bounding boxes do not meet.
    let m = env.model();
    let robot_bodies: Vec<usize> = (0..m.ffi().nbody as usize).filter(|&b| m.id_to_name(mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_BODY, b).is_some_and(|n| n.starts_with("panda0"))).collect();
    let mut fixtures = Vec::new();
    for task in Task::ALL {
        env.set_task(task).unwrap();
        fixtures.extend(env.fixture_geoms().unwrap());
    }
    // Each task's joint at 0 (the reset), half way and at its goal: the doors' swings included.
    let swings: Vec<(Task, f64)> = Task::ALL.iter().flat_map(|&t| [(t, 0.0), (t, 0.5), (t, 1.0)]).collect();
    for (seed, (task, fraction)) in (0..20).zip(swings.iter().cycle()) {
        env.set_task(*task).unwrap();
        env.placement(seed).unwrap();
        env.set_task_joint(task.goal() * fraction);
        let m = env.model();
        let (pos, mat, aabb) = (env.data.geom_xpos(), env.data.geom_xmat(), m.geom_aabb());
        // World-aligned box of geom g: centre and half extents from its local box (MuJoCo's geom_aabb) and orientation.
        let world_box = |g: usize| -> ([f64; 3], [f64; 3]) {
            let r = &mat[g];
            let centre = std::array::from_fn(|i| pos[g][i] + (0..3).map(|j| r[3 * i + j] * aabb[g][j]).sum::<f64>());
            let half = std::array::from_fn(|i| (0..3).map(|j| r[3 * i + j].abs() * aabb[g][3 + j]).sum::<f64>());
            (centre, half)
        };
        let robot: Vec<usize> = (0..m.ffi().ngeom as usize).filter(|&g| robot_bodies.contains(&(m.geom_bodyid()[g] as usize))).collect();
        for (&d, spec) in env.distractor_geoms.iter().zip(DISTRACTORS.iter()) {
            let (dc, dh) = world_box(d);
            for &g in robot.iter().chain(&fixtures) {
                let (gc, gh) = world_box(g);
                let apart = (0..3).any(|k| (dc[k] - gc[k]).abs() > dh[k] + gh[k]);
                assert!(apart, "seed {seed}, {task} at {fraction} of its goal: distractor {spec:?} overlaps geom {g}");
            }
        }
    }
    // Visual only: the sliding door's expert moves exactly as without them.
    env.set_task(Task::SdoorOpen).unwrap();
    let run = |env: &mut Kitchen, shift: Shift| {
        shifts::apply(env, &base, shift).unwrap();
        let placement = env.placement(3).unwrap();
        let mut q = Vec::new();
        run_expert(env, &placement, HORIZON, |env, _| { q.push(env.proprio()); Ok(()) }).unwrap();
        q
    };
    assert_eq!(run(&mut env, Shift::None), run(&mut env, Shift::Hard), "distractors changed the physics");
}

/// Two workers needing the same privileged encoder: one trains it, the other waits and finds it.
#[test]
fn the_privileged_encoder_is_trained_once_by_workers_sharing_its_folder() {
    use egossl::eval::privileged::{train_if_missing_with, Settings};
    use egossl::eval::protocol::Protocol;
    let dir = tempfile::tempdir().unwrap();
    let target = dir.path().join("privileged/sdoor_open");
    let p = Protocol { image_size: 32, horizon: 20, ..Protocol::quick() };
    let s = Settings { episodes: 2, max_steps: 20, check_every: 10, patience: 1, batch: 8, img_size: 32, ..Settings::default() };
    let lease = std::time::Duration::from_secs(60);
    let trained: Vec<bool> = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..2).map(|_| scope.spawn(|| train_if_missing_with(&target, &p, egossl::eval::kitchen::task::Task::SdoorOpen, lease, &s).unwrap())).collect();
        workers.into_iter().map(|w| w.join().unwrap()).collect()
    });
    assert_eq!(trained.iter().filter(|t| **t).count(), 1, "trained {trained:?}");
    assert!(target.join(egossl::encoder::CONFIG).is_file());
    assert!(!train_if_missing_with(&target, &p, egossl::eval::kitchen::task::Task::SdoorOpen, lease, &s).unwrap(), "present: not trained again");
}

/// The kitchen's label maps for the segmentation score: the arm and the
/// sliding door are where painting them changes the frame (the door's label
/// is the door's painted mask), distractors are objects only when a shift
/// shows them, and every label is a listed object.
#[test]
fn kitchen_label_maps_name_each_visible_object_and_shown_distractors() {
    use egossl::eval::segscore::{kitchen_labels, objects, FIRST_DISTRACTOR_LABEL, KITCHEN_OBJECTS};
    let mut env = Kitchen::new(64).unwrap();
    let baseline = Baseline::of(&env);
    let placement = env.placement(3).unwrap();
    env.reset(&placement);
    let (_, labels) = kitchen_labels(&mut env, View::Left).unwrap();
    let present = objects(&labels);
    assert!(present.contains(&1) && present.contains(&3), "arm and sliding door visible from the left: {present:?}");
    assert!(present.iter().all(|&l| KITCHEN_OBJECTS.iter().any(|o| o.0 == l)), "{present:?}");
    let door = egossl::eval::attention::fixture_mask(&mut env, View::Left).unwrap();
    let labelled: Vec<bool> = labels.iter().map(|&l| l == 3).collect();
    let agree = door.iter().zip(&labelled).filter(|(a, b)| a == b).count();
    assert!(agree as f64 >= 0.99 * door.len() as f64, "{agree} of {} pixels agree with the door's painted mask", door.len());
    shifts::apply(&mut env, &baseline, Shift::Hard).unwrap();
    let (_, labels) = kitchen_labels(&mut env, View::Left).unwrap();
    assert!(objects(&labels).iter().any(|&l| l >= FIRST_DISTRACTOR_LABEL), "the hard shift's distractors are objects");
    shifts::apply(&mut env, &baseline, Shift::None).unwrap();
    let (_, labels) = kitchen_labels(&mut env, View::Left).unwrap();
    assert!(objects(&labels).iter().all(|&l| l < FIRST_DISTRACTOR_LABEL), "hidden distractors are not");
}

#[test]
fn the_report_sets_the_segmentation_score_beside_out_of_domain_success() {
    use egossl::eval::report::{segscore_section, SegPoint};
    let dir = tempfile::tempdir().unwrap();
    let mut results = Vec::new();
    for (row, unshifted, shifted) in [("dino", 8, 2), ("mae", 7, 5), ("dino_random_init", 9, 6)] {
        results.push(run(row, 0, Shift::None, None, &outcomes(unshifted, 10)));
        results.push(run(row, 0, Shift::Wood, None, &outcomes(shifted, 10)));
    }
    let point = |row: &str, score: f64| SegPoint { row: row.into(), score, interval: (score - 0.01, score + 0.01), images: 8 };
    // `absent` has a score but no episodes: no point.
    let points = [point("dino", 0.10), point("mae", 0.20), point("dino_random_init", 0.30), point("absent", 0.9)];
    let md = segscore_section(&results, &points, dir.path(), "##").unwrap();
    assert!(md.contains("| dino | 10.0 [9.0, 11.0] (8 frames) | 8/10"), "{md}");
    assert!(!md.contains("| absent |"), "{md}");
    // x = 10, 20, 30 and OOD y = 20, 50, 60 (%): sxy = 400, sxx = 200, syy = 866.67, so R² = 400² / (200 x 866.67) = 0.923;
    // the ranks agree exactly (Spearman 1); in-domain 80, 70, 90 vs OOD: sxy = 100, sxx = 200, syy = 866.67, R² = 0.058.
    assert!(md.contains("| R² of out-of-domain success on the segmentation score | 0.92 ["), "{md}");
    assert!(md.contains("| rank correlation of the two (Spearman) | 1.00 ["), "{md}");
    assert!(md.contains("| R² of out-of-domain success on in-domain success | 0.06 ["), "{md}");
    assert!(md.contains("Only 3 representations"), "{md}");
    let png = image::open(dir.path().join("segscore.png")).unwrap();
    assert!(png.width() > 500 && png.height() > 500);
    // One point: the fit is undefined, said so, not printed as a number.
    let one = segscore_section(&results, &points[..1], dir.path(), "##").unwrap();
    assert!(one.contains("undefined (fewer than 2 points"), "{one}");
    // Two points: every line through them fits exactly, so no fit is printed as a number either.
    let two = segscore_section(&results, &points[..2], dir.path(), "##").unwrap();
    assert!(two.contains("| R² of out-of-domain success on the segmentation score | undefined (2 points"), "{two}");
    assert!(!two.contains("| 1.00 ["), "{two}");
    assert_eq!(segscore_section(&results, &[], dir.path(), "##").unwrap(), "");
}

#[test]
fn segscore_points_pool_runs_and_score_a_masked_row_by_its_kept_head() {
    use egossl::encoder::{Encoder, Pooling};
    use egossl::eval::{attention, protocol::Protocol, segscore, Row};
    use egossl::models::{Arch, ModelConfig};
    let dir = tempfile::tempdir().unwrap();
    let model = ModelConfig { arch: Arch::VitTiny, img_size: 32, patch_size: 8, ..Default::default() };
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    Encoder::random(&model, tch::Device::Cpu, Pooling::Cls, 0).unwrap().save(&a, None).unwrap();
    Encoder::random(&model, tch::Device::Cpu, Pooling::Cls, 1).unwrap().save(&b, None).unwrap();
    let p = Protocol { image_size: 64, ..Protocol::quick() };
    let network = egossl::objectives::Network::Teacher;
    let rows = [
        Row::Encoder { row: "vit".into(), pretrain_seed: Some(0), path: a.clone(), network, head_masking: true },
        Row::Encoder { row: "vit".into(), pretrain_seed: Some(1), path: b.clone(), network, head_masking: false },
        Row::Control(egossl::eval::bc::Control::State),
    ];
    let points = egossl::eval::segscore_points(&rows, &p, tch::Device::Cpu).unwrap();
    let names: Vec<&str> = points.iter().map(|s| s.row.as_str()).collect();
    assert_eq!(names, ["vit", "vit_fixture_head", "vit_segmenting_head", "vit_random_head"], "runs pooled, the control has no point");
    // Recomputed here from the same frames: the row pools both runs' frames; the masked rows are run 0's kept heads alone.
    let samples = segscore::held_out_samples(egossl::eval::SEGSCORE_FRAMES, p.image_size, 32).unwrap();
    let load = |f: &std::path::Path| Encoder::load(f, tch::Device::Cpu, network, None).unwrap();
    let (sa, sb) = (segscore::score("a", &load(&a), &samples, 0.9).unwrap(), segscore::score("b", &load(&b), &samples, 0.9).unwrap());
    assert_eq!(points[0].images, sa.images + sb.images);
    assert!((points[0].score - (sa.score + sb.score) / 2.0).abs() < 1e-12, "{} vs {} and {}", points[0].score, sa.score, sb.score);
    let heads = attention::masking_heads(&load(&a), p.image_size, View::Left, egossl::eval::kitchen::task::Task::SdoorOpen).unwrap().unwrap();
    assert!((points[1].score - sa.heads[heads.fixture as usize].score).abs() < 1e-12);
    assert!((points[2].score - sa.heads[heads.segmenting as usize].score).abs() < 1e-12);
    assert!((points[3].score - sa.heads[heads.other as usize].score).abs() < 1e-12);
    // The segmenting head is the best-Jaccard head on the fixture: counted here pixel by pixel, none segments it better.
    let mut env = Kitchen::new(p.image_size).unwrap();
    env.set_task(egossl::eval::kitchen::task::Task::SdoorOpen).unwrap();
    let placement = env.placement(0).unwrap();
    env.reset(&placement);
    let fixture = attention::mask_to_input(&attention::fixture_mask(&mut env, View::Left).unwrap(), p.image_size as u32, 32);
    let masks = attention::head_masks(&attention::cls_patch_attention(&load(&a), &env.render(View::Left).unwrap()).unwrap(), 32, 0.9);
    let jaccards: Vec<f64> = (0..masks.size()[0])
        .map(|h| {
            let head = Vec::<f32>::try_from(masks.get(h).flatten(0, -1)).unwrap();
            let inter = head.iter().zip(&fixture).filter(|(m, f)| **m > 0.5 && **f).count() as f64;
            let union = head.iter().zip(&fixture).filter(|(m, f)| **m > 0.5 || **f).count() as f64;
            inter / union
        })
        .collect();
    assert!(jaccards.iter().all(|&j| j <= jaccards[heads.segmenting as usize]), "{jaccards:?}, chosen {}", heads.segmenting);
    assert!(points.iter().all(|s| s.interval.0 <= s.score && s.score <= s.interval.1));
}

/// The Kitchens of one thread share its one renderer (one EGL context for
/// every lane) and each renders as if it were alone: no state of one shows
/// in another's frame, and another thread's renderer draws the same pixels.
#[test]
fn kitchens_on_a_thread_share_one_renderer_and_each_renders_as_if_alone() {
    use egossl::eval::renderer::count_on_this_thread;
    let frames = std::thread::spawn(|| {
        let mut a = Kitchen::new(32).unwrap();
        let pa = a.placement(1).unwrap();
        a.reset(&pa);
        let first = a.render(View::Left).unwrap();
        let mut b = Kitchen::new(32).unwrap();
        let pb = b.placement(2).unwrap();
        b.reset(&pb);
        shifts::apply(&mut b, &Baseline::of(&a), Shift::Darker).unwrap();
        let other = b.render(View::Right).unwrap();
        let again = a.render(View::Left).unwrap();
        let renderers = count_on_this_thread();
        drop(b);
        let after_drop = a.render(View::Left).unwrap();
        (first, other, again, after_drop, renderers)
    })
    .join()
    .unwrap();
    let (first, other, again, after_drop, renderers) = frames;
    assert_eq!(renderers, 1, "two Kitchens of one size on one thread made {renderers} renderers");
    assert!(changed(&first, &other).iter().filter(|c| **c).count() > first.len() / 3 / 4, "the second Kitchen drew the first one's frame");
    assert_eq!(first, again, "the second Kitchen's placement, shift or view leaked into the first one's frame");
    assert_eq!(first, after_drop, "dropping a Kitchen changed its thread-mate's frame");
    let elsewhere = std::thread::spawn(|| {
        let mut c = Kitchen::new(32).unwrap();
        let p = c.placement(1).unwrap();
        c.reset(&p);
        c.render(View::Left).unwrap()
    })
    .join()
    .unwrap();
    assert_eq!(first, elsewhere, "another thread's renderer drew other pixels");
}

/// The rendering path as a grid uses it, condensed (`egossl bench rollouts
/// --stress N` runs it longer): expert renders on this thread, then pools
/// of 2 workers x 3 lanes made and dropped, every shift and view; the
/// episodes all come back whole and no renderer outlives its use: resident
/// memory stays flat from round to round (with a context per Kitchen, each
/// dropped one stayed allocated, about 50 MB a Kitchen at 64 px).
#[test]
fn the_rendering_path_survives_pools_made_and_dropped_round_after_round() {
    let mut rounds_seen = Vec::new();
    let mut resident = Vec::new();
    let count = egossl::eval::rollouts::stress(30, 6, 2, 3, 64, |c| {
        rounds_seen.push(c.episodes);
        resident.push(egossl::util::rss_mib());
    })
    .unwrap();
    assert_eq!((count.rounds, count.episodes), (5, 30));
    assert_eq!(rounds_seen, vec![6, 12, 18, 24, 30]);
    assert!(count.env_steps > 30 && count.env_steps <= 30 * HORIZON, "{count:?}");
    assert!(count.main_thread_frames >= 5, "{count:?}");
    // Rounds 2 to 5 made and dropped 4 x 6 lane Kitchens (and their threads).
    let growth = resident[4] - resident[1];
    assert!(growth < 150.0, "resident memory grew {growth:.0} MiB over 24 Kitchens made and dropped: {resident:?}");
    assert_eq!(egossl::eval::renderer::count_on_this_thread(), 1, "the calling thread keeps one renderer for its Kitchens of one size");
}

#[test]
fn closest_points_of_two_segments_match_hand_worked_values() {
    use egossl::eval::kitchen::reach::closest_params;
    // The x axis s in [-1, 1] against a vertical segment above x = 0, y = 2 at z 0.5..1.5:
    // the nearest pair is the origin and the segment's bottom end.
    let (s, t) = closest_params([0.0; 3], [1.0, 0.0, 0.0], (-1.0, 1.0), [0.0, 2.0, 1.0], [0.0, 0.0, 1.0], (-0.5, 0.5));
    assert!((s - 0.0).abs() < 1e-9 && (t + 0.5).abs() < 1e-9, "({s}, {t})");
    // Two skew lines crossing over (0.3, 0): s = 0.3 on the first, t = 0.5 on the second (its point (0.3, 0, 0.2)).
    let inv = std::f64::consts::FRAC_1_SQRT_2;
    let (s, t) = closest_params([0.0; 3], [1.0, 0.0, 0.0], (-1.0, 1.0), [0.3 - 0.5 * inv, -0.5 * inv, 0.2], [inv, inv, 0.0], (-1.0, 1.0));
    assert!((s - 0.3).abs() < 1e-6 && (t - 0.5).abs() < 1e-6, "({s}, {t})");
    // The first segment stops at s = 0.1, short of the crossing: the second's nearest point is then its projection.
    let (s, t) = closest_params([0.0; 3], [1.0, 0.0, 0.0], (-1.0, 0.1), [0.3 - 0.5 * inv, -0.5 * inv, 0.2], [inv, inv, 0.0], (-1.0, 1.0));
    assert!((s - 0.1).abs() < 1e-6 && (t - (0.5 - 0.2 * inv)).abs() < 1e-6, "({s}, {t})");
}

#[test]
fn the_reach_search_finds_the_sliding_door_handle_and_not_the_left_door_at_its_success_edge() {
    use egossl::eval::kitchen::reach::{closest, default_angles, REACHED};
    use egossl::eval::kitchen::task::Task;
    use rand::SeedableRng;
    let mut env = Kitchen::new(16).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut at = |env: &mut Kitchen, task: Task, seed: u64, angle: f64, restarts: usize| {
        env.set_task(task).unwrap();
        let placement = env.placement(seed).unwrap();
        env.reset(&placement);
        env.set_task_joint(angle);
        closest(env, restarts, &mut rng)
    };
    env.set_task(Task::SdoorOpen).unwrap();
    for angle in default_angles(&env) {
        let c = at(&mut env, Task::SdoorOpen, 0, angle, 10);
        assert!(c.distance < REACHED, "the sliding door's handle at {angle}: {:.3} m", c.distance);
    }
    env.set_task(Task::LdoorOpen).unwrap();
    let [closed, edge] = default_angles(&env)[..] else { panic!("two default angles") };
    assert!((closed - 0.0).abs() < 1e-12 && (edge - -1.01445).abs() < 1e-4, "left door's band edge {edge}: -1.25 + 0.15 x 1.57");
    // Placement 0 puts the desk back and to the left: the pads stay centimetres short with the arm stretched.
    let c = at(&mut env, Task::LdoorOpen, 0, edge, 20);
    assert!(c.distance > 0.05, "left door at its success edge, placement 0: {:.3} m", c.distance);
    assert!(at(&mut env, Task::LdoorOpen, 0, closed, 20).distance < c.distance, "the closed door's handle is nearer");
}
