//! FrankaKitchen on real MuJoCo: the scene, the expert, the success rule,
//! the shifts' pixels, BC fitting and its randomness, the statistics and
//! the report tables.

use egossl::eval::bc::{rows, Inputs, Policy};
use egossl::eval::expert::{run_expert, run_expert_perturbed, Perturbation};
use egossl::eval::kitchen::{episode_success, Kitchen, Placement, View, DT, HORIZON, MAX_JOINT_VELOCITY, SUCCESS_OPENING};
use egossl::eval::protocol::{EpisodeRecord, Evaluation, RunResult};
use egossl::eval::report::{figure2, markdown_table, Count};
use egossl::eval::shifts::{self, Baseline, Shift};
use tch::Tensor;

#[test]
fn the_expert_succeeds_within_the_50_step_horizon_and_its_replay_fails_elsewhere() {
    let mut env = Kitchen::new(64).unwrap();
    assert_eq!(HORIZON, 50);
    assert!(env.door_opening().abs() < 1e-6, "door starts closed");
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
    assert!(!env.success(), "replay succeeded at {:.3} m", env.door_opening());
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
    let door_mask = egossl::eval::attention::door_mask(&mut env, view).unwrap();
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
    let episodes = outcomes.iter().enumerate().map(|(i, &success)| EpisodeRecord { start: 20_000 + i as u64, success, steps: 50, success_step: None, max_opening: 0.0 }).collect();
    let evaluations = vec![Evaluation { step: 1000, train_loss: 0.1, val_action_error: 0.1, val_successes: 3, val_episodes: 4 }];
    RunResult { encoder: enc.into(), seed, demos: 5, view: View::Left, shift, eval_view, chosen_step: 1000, episodes, evaluations }
}

fn outcomes(k: usize, n: usize) -> Vec<bool> {
    (0..n).map(|i| i < k).collect()
}

#[test]
fn figure2_pools_episodes_into_k_of_n_with_wilson_intervals() {
    let results = vec![
        run("dino", 0, Shift::None, None, &outcomes(1, 5)),
        run("dino", 1, Shift::None, None, &outcomes(1, 5)),
        run("dino", 0, Shift::Wood, None, &outcomes(0, 5)),
        run("dino", 1, Shift::Wood, None, &outcomes(2, 5)),
        run("dino", 0, Shift::None, Some(View::Front), &outcomes(5, 5)),
    ];
    let table = figure2(&results, &[Shift::None, Shift::Wood]);
    let cols = &table[0].1;
    // none pools both seeds (2/10) and leaves out the viewpoint run.
    assert_eq!(cols[0], ("none".to_owned(), Count { k: 2, n: 10 }));
    assert_eq!(cols[1], ("wood".to_owned(), Count { k: 2, n: 10 }));
    assert_eq!(cols[2].0, "all_shifts");
    // Wilson 95% for 2/10 by hand: centre (0.2 + 1.96^2/20) / (1 + 1.96^2/10) = 0.28326,
    // half-width 1.96 / 1.38415 x sqrt(0.016 + 1.96^2/400) = 0.22658 -> (0.0567, 0.5098).
    let (lo, hi) = cols[0].1.interval();
    assert!((lo - 0.0567).abs() < 5e-4 && (hi - 0.5098).abs() < 5e-4, "({lo}, {hi})");
    let md = markdown_table(&table);
    assert!(md.contains("| dino | 2/10 (20.0%, 5.7–51.0) | 2/10 (20.0%, 5.7–51.0) | 2/10 (20.0%, 5.7–51.0) |"), "{md}");
    // Zero successes still print an interval, never a bare 0 ± 0.
    assert_eq!(egossl::eval::stats::format_rate(0, 20), "0/20 (0.0%, 0.0–16.1)");
}

#[test]
fn figure3_and_the_viewpoint_table_pool_their_conditions() {
    use egossl::eval::report::{figure3, viewpoint};
    let results = vec![
        run("dino", 0, Shift::None, None, &outcomes(3, 4)),
        run("dino", 0, Shift::Wood, None, &outcomes(1, 4)),
        run("dino", 0, Shift::None, Some(View::Front), &outcomes(1, 4)),
        run("dino", 0, Shift::None, Some(View::Right), &outcomes(2, 4)),
        run("dino_door_head1", 0, Shift::None, None, &outcomes(4, 4)),
        run("dino_door_head1", 0, Shift::Wood, None, &outcomes(2, 4)),
        run("dino_random_head2", 0, Shift::None, None, &outcomes(0, 4)),
        run("dino_random_head2", 0, Shift::Wood, None, &outcomes(1, 4)),
        run("mae", 0, Shift::None, None, &outcomes(4, 4)),
        run("mae", 0, Shift::Wood, None, &outcomes(4, 4)),
    ];
    let fig3 = figure3(&results, &[Shift::None, Shift::Wood]);
    let rows: Vec<(&str, Vec<usize>)> = fig3.iter().map(|(e, c)| (e.as_str(), c.iter().map(|c| c.1.k).collect())).collect();
    assert_eq!(rows, vec![("dino", vec![3, 1]), ("dino_door_head1", vec![4, 2]), ("dino_random_head2", vec![0, 1])]);
    assert_eq!(fig3[0].1.iter().map(|c| c.0.as_str()).collect::<Vec<_>>(), ["none", "all_shifts"]);
    let views = viewpoint(&results);
    assert_eq!(views.len(), 1, "only dino has viewpoint runs");
    let cols: Vec<(&str, usize, usize)> = views[0].1.iter().map(|c| (c.0.as_str(), c.1.k, c.1.n)).collect();
    assert_eq!(cols, [("same_view", 3, 4), ("to_front", 1, 4), ("to_right", 2, 4), ("other_views", 3, 8)]);
    // Masked variants stay out of Figure 2.
    assert_eq!(figure2(&results, &[Shift::None]).iter().map(|r| r.0.as_str()).collect::<Vec<_>>(), ["dino", "mae"]);
}

#[test]
fn the_paired_bootstrap_follows_its_definition() {
    use egossl::eval::stats::paired_bootstrap;
    use std::collections::BTreeMap;
    // a always wins where b loses: the difference is 1 in every resample.
    let all = BTreeMap::from([(0, vec![(true, false); 20])]);
    let p = paired_bootstrap(&all, 500).unwrap();
    assert_eq!((p.diff, p.lo, p.hi, p.pairs), (1.0, 1.0, 1.0, 20));
    // Equal outcomes on every pair: 0 with no spread, so nothing separates.
    let same = BTreeMap::from([(0, vec![(true, true), (false, false), (true, true)])]);
    let p = paired_bootstrap(&same, 500).unwrap();
    assert_eq!((p.diff, p.lo, p.hi), (0.0, 0.0, 0.0));
    assert!(!p.separates());
    // 10 pairs a-only and 10 b-only: mean 0, a wide interval around it.
    let mixed = BTreeMap::from([(0, [vec![(true, false); 10], vec![(false, true); 10]].concat())]);
    let p = paired_bootstrap(&mixed, 2000).unwrap();
    assert!(p.diff == 0.0 && p.lo < -0.2 && p.hi > 0.2 && !p.separates(), "{p:?}");
}

#[test]
fn the_instrument_check_needs_the_state_ceiling_and_privileged_above_blind() {
    use egossl::eval::report::{instrument_check, summary};
    let base = |state: usize, privileged: usize| {
        vec![
            run("state", 0, Shift::None, None, &outcomes(state, 50)),
            run("blind", 0, Shift::None, None, &outcomes(10, 50)),
            run("privileged", 0, Shift::None, None, &outcomes(privileged, 50)),
            run("dino", 0, Shift::None, None, &outcomes(20, 50)),
            run("dino", 0, Shift::Wood, None, &outcomes(20, 20)),
            run("mae", 0, Shift::None, None, &outcomes(20, 50)),
            run("mae", 0, Shift::Wood, None, &outcomes(2, 20)),
        ]
    };
    let (ok, why) = instrument_check(&base(46, 40));
    assert!(ok, "{why}");
    let (ok, why) = instrument_check(&base(44, 40));
    assert!(!ok && why.contains("44/50") && why.contains("behaviour cloning"), "88% is below the 90% ceiling: {why}");
    let (ok, why) = instrument_check(&base(46, 18));
    assert!(!ok && why.contains("visual pathway"), "16 points over blind is below 20: {why}");
    let text = summary(&base(46, 18));
    assert!(text.starts_with("**Instrument check: failed"), "{text}");
    // dino 20/20 vs mae 2/20 under shift, paired on the same starts: outside the noise.
    let text = summary(&base(46, 40));
    assert!(text.starts_with("**Instrument check: passed"), "{text}");
    assert!(text.contains("**dino** leads") && text.contains("outside the noise"), "{text}");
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
    use egossl::eval::expert::{demo_dir, Demo};
    let dir = tempfile::tempdir().unwrap();
    let mut env = Kitchen::new(64).unwrap();
    let first = Demo::cached(&mut env, dir.path(), 7, &[View::Front], HORIZON).unwrap();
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
    std::fs::write(demo_dir(dir.path(), 7).join("front").join("003.png"), b"not a png").unwrap();
    let again = Demo::cached(&mut env, dir.path(), 7, &[View::Front], HORIZON).unwrap();
    assert_eq!(again.actions.len(), first.actions.len(), "the corrupt demo was not re-recorded");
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
    let reps = vec![("state".to_owned(), Representation::Control(Control::State))];
    let results = run(&reps, &p, &dir.path().join("demos"), &dir.path().join("eval"), 2, false).unwrap();
    let k: usize = results.iter().map(|r| r.successes()).sum();
    let n: usize = results.iter().map(|r| r.episodes.len()).sum();
    assert_eq!(n, 50);
    // The instrument check's ceiling: at least 90% with no shift (50/50 with this seed; 247/250 over seeds 0-4).
    assert!(k >= 45, "the state oracle reached only {k}/{n}: the probe's behaviour cloning falls short of the ceiling");
}

#[test]
fn clustered_visual_meshes_keep_their_shape_with_far_fewer_triangles() {
    use egossl::eval::meshes::{cluster, read_stl, CELLS};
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
fn lock_step_and_alone(rep: &egossl::eval::bc::Representation, policy: &Policy, tasks: &[egossl::eval::rollouts::Task], horizon: usize, image_size: usize) -> (Vec<egossl::eval::expert::Episode>, Vec<egossl::eval::expert::Episode>) {
    use egossl::eval::rollouts::RolloutPool;
    std::thread::scope(|scope| {
        let shared = RolloutPool::start(scope, 2, 3, image_size).unwrap();
        let together = shared.run(rep, policy, tasks.to_vec(), horizon).unwrap();
        let single = RolloutPool::start(scope, 1, 3, image_size).unwrap();
        let alone = tasks.iter().map(|t| single.run(rep, policy, vec![*t], horizon).unwrap().remove(0)).collect();
        (together, alone)
    })
}

fn assert_same_episodes(together: &[egossl::eval::expert::Episode], alone: &[egossl::eval::expert::Episode]) {
    for (i, (a, b)) in together.iter().zip(alone).enumerate() {
        assert_eq!((a.success, a.steps, a.success_step), (b.success, b.steps, b.success_step), "task {i}: lock-step {a:?} vs alone {b:?}");
        assert_eq!(a.max_opening.to_bits(), b.max_opening.to_bits(), "task {i}: the door moved differently in lock-step ({} vs {})", a.max_opening, b.max_opening);
    }
}

#[test]
fn lock_step_rollouts_give_each_task_the_episode_it_gets_alone() {
    use egossl::eval::bc::{training_rows, Control, Representation};
    use egossl::eval::protocol::DemoSet;
    use egossl::eval::rollouts::Task;
    let dir = tempfile::tempdir().unwrap();
    let mut env = Kitchen::new(64).unwrap();
    let demos = DemoSet::collect(&mut env, dir.path(), &[View::Left], HORIZON, 30, 0).unwrap();
    let trained = |rep: &Representation| {
        let (x, y) = training_rows(rep, &demos.train, View::Left);
        let policy = Policy::new(x.size()[1], 0);
        policy.fit(&Inputs::Frozen(x), &y, 3000, 32, 1e-3, 0, |_, _, _| Ok(())).unwrap();
        policy
    };
    let distinct = |episodes: &[egossl::eval::expert::Episode]| episodes.iter().map(|e| (e.steps, e.max_opening.to_bits())).collect::<std::collections::BTreeSet<_>>().len();
    // Briefly trained policies succeed at different steps, so lanes finish and take new tasks
    // mid-run (2 workers x 3 lanes); with `pixels` the lanes render, and neighbouring lanes hold
    // other shifts and views, which a lane's next task must not inherit.
    let state = Representation::Control(Control::State);
    let tasks: Vec<Task> = (0..10).map(|e| Task { shift: Shift::None, view: View::Left, seed: 30_000 + e }).collect();
    let (together, alone) = lock_step_and_alone(&state, &trained(&state), &tasks, HORIZON, 64);
    let ends: std::collections::BTreeSet<usize> = together.iter().map(|e| e.steps).collect();
    assert!(ends.len() >= 3, "episodes ended at steps {ends:?}: too few distinct ends to exercise lanes refilling mid-run");
    assert_same_episodes(&together, &alone);

    let pixels = Representation::Control(Control::Pixels);
    let scenes = [Shift::None, Shift::Darker, Shift::None, Shift::Tile, Shift::None, Shift::Brighter, Shift::None, Shift::Wood];
    let mut tasks: Vec<Task> = scenes.iter().enumerate().map(|(e, &shift)| Task { shift, view: View::Left, seed: 31_000 + e as u64 }).collect();
    tasks.insert(3, Task { shift: Shift::None, view: View::Right, seed: 31_100 });
    let (together, alone) = lock_step_and_alone(&pixels, &trained(&pixels), &tasks, HORIZON, 64);
    assert!(distinct(&together) >= 4, "{together:?}: episodes too alike for the test to see a mix-up");
    assert_same_episodes(&together, &alone);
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
