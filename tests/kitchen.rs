//! FrankaKitchen on real MuJoCo: the scene, the expert, the success rule,
//! the shifts' pixels, BC fitting and the Figure-2 aggregation.

use egossl::eval::bc::{rows, Inputs, Policy};
use egossl::eval::expert::run_expert;
use egossl::eval::kitchen::{is_success, Kitchen, Placement, View, HORIZON, SUCCESS_OPENING};
use egossl::eval::protocol::RunResult;
use egossl::eval::report::{figure2, markdown_table};
use egossl::eval::shifts::{self, Baseline, Shift};
use tch::Tensor;

#[test]
fn the_expert_opens_the_door_and_its_replay_fails_elsewhere() {
    let mut env = Kitchen::new(64).unwrap();
    assert!(env.door_opening().abs() < 1e-6, "door starts closed");
    let mut actions = Vec::new();
    let a = Placement { kitchen_xy: [0.05, 0.035], arm_noise: [0.0; 7] };
    let ep = run_expert(&mut env, &a, HORIZON, |_, act| {
        actions.push(*act);
        Ok(())
    })
    .unwrap();
    assert!(ep.success && env.door_opening() >= SUCCESS_OPENING, "expert failed: {ep:?}");
    for seed in [3, 4] {
        let ep = run_expert(&mut env, &Placement::sample(seed), HORIZON, |_, _| Ok(())).unwrap();
        assert!(ep.success, "seed {seed}: {ep:?}");
    }
    // The same actions, open loop, with the kitchen elsewhere.
    env.reset(&Placement { kitchen_xy: [-0.05, -0.035], arm_noise: [0.0; 7] });
    for act in &actions {
        env.step(act);
    }
    assert!(!env.success(), "replay succeeded at {:.3} m", env.door_opening());
}

#[test]
fn success_is_decided_at_75_percent_of_the_goal() {
    assert!(!is_success(0.329) && is_success(0.331) && (SUCCESS_OPENING - 0.33).abs() < 1e-12);
    let mut env = Kitchen::new(64).unwrap();
    for (opening, expected) in [(0.32, false), (0.34, true)] {
        env.reset(&Placement::nominal());
        env.data.qpos_mut()[19] = opening;
        env.data.forward();
        assert_eq!(env.success(), expected, "door at {opening}");
    }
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
    use egossl::export::{Encoder, Pooling};
    let model = egossl::config::ModelConfig { arch: "vit_tiny".into(), img_size: 32, ..Default::default() };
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

#[test]
fn figure2_averages_demos_and_views_then_takes_mean_and_se_over_seeds() {
    let r = |seed, demos, view, shift, s| RunResult { encoder: "dino".into(), seed, demos, view, shift, eval_view: None, curve: vec![(1000, s)], max_success: s };
    let results = vec![
        r(0, 5, View::Left, Shift::None, 0.4),
        r(0, 10, View::Left, Shift::None, 0.8),
        r(1, 5, View::Left, Shift::None, 0.2),
        r(1, 10, View::Left, Shift::None, 0.2),
        r(0, 5, View::Left, Shift::Wood, 0.1),
        r(0, 10, View::Left, Shift::Wood, 0.3),
        r(1, 5, View::Left, Shift::Wood, 0.0),
        r(1, 10, View::Left, Shift::Wood, 0.0),
    ];
    let table = figure2(&results, &[Shift::None, Shift::Wood]);
    let cols = &table[0].1;
    // none: seed means 0.6 and 0.2 -> mean 0.4, s.e. = sd / sqrt(2) = 0.28284 / 1.41421 = 0.2.
    assert!((cols[0].1 - 0.4).abs() < 1e-12 && (cols[0].2 - 0.2).abs() < 1e-12, "{cols:?}");
    // wood: 0.2 and 0.0 -> 0.1 +- 0.1; mean over shifts = wood alone.
    assert!((cols[1].1 - 0.1).abs() < 1e-12 && (cols[1].2 - 0.1).abs() < 1e-12);
    assert_eq!(cols[2].0, "mean_shifted");
    assert!((cols[2].1 - 0.1).abs() < 1e-12);
    let md = markdown_table(&table);
    assert!(md.contains("| dino | 40.0 ± 20.0 | 10.0 ± 10.0 | 10.0 ± 10.0 |"), "{md}");
}

#[test]
fn figure3_reads_the_last_evaluation_and_viewpoint_columns_average_other_views() {
    use egossl::eval::report::{figure3, viewpoint};
    let r = |enc: &str, shift, eval_view, curve: Vec<(usize, f64)>| {
        let max_success = curve.iter().map(|c| c.1).fold(0.0, f64::max);
        RunResult { encoder: enc.into(), seed: 0, demos: 5, view: View::Left, shift, eval_view, curve, max_success }
    };
    let results = vec![
        r("dino", Shift::None, None, vec![(500, 0.75), (1000, 0.5)]),
        r("dino", Shift::Wood, None, vec![(500, 0.5), (1000, 0.25)]),
        r("dino", Shift::None, Some(View::Front), vec![(500, 0.0), (1000, 0.2)]),
        r("dino", Shift::None, Some(View::Right), vec![(500, 0.4), (1000, 0.0)]),
        r("dino_door_head1", Shift::None, None, vec![(500, 1.0), (1000, 0.75)]),
        r("dino_door_head1", Shift::Wood, None, vec![(500, 0.0), (1000, 0.5)]),
        r("dino_random_head2", Shift::None, None, vec![(500, 0.25), (1000, 0.0)]),
        r("dino_random_head2", Shift::Wood, None, vec![(500, 0.25), (1000, 0.25)]),
        r("mae", Shift::None, None, vec![(1000, 1.0)]),
        r("mae", Shift::Wood, None, vec![(1000, 1.0)]),
    ];
    let fig3 = figure3(&results, &[Shift::None, Shift::Wood]);
    let rows: Vec<(&str, Vec<f64>)> = fig3.iter().map(|(e, c)| (e.as_str(), c.iter().map(|c| c.1).collect())).collect();
    // Final evaluation, not the maximum; mae has no masked variants, so it is not in Figure 3.
    assert_eq!(rows, vec![("dino", vec![0.5, 0.25]), ("dino_door_head1", vec![0.75, 0.5]), ("dino_random_head2", vec![0.0, 0.25])]);
    assert_eq!(fig3[0].1.iter().map(|c| c.0.as_str()).collect::<Vec<_>>(), ["none", "mean_shifted"]);
    let views = viewpoint(&results);
    let dino = &views.iter().find(|(e, _)| e == "dino").unwrap().1;
    let cols: Vec<(&str, f64)> = dino.iter().map(|c| (c.0.as_str(), c.1)).collect();
    // Max success: same view 0.75, front 0.2, right 0.4, their mean 0.3.
    assert_eq!(cols.len(), 4);
    for ((name, value), (want_name, want)) in cols.iter().zip([("same_view", 0.75), ("to_front", 0.2), ("to_right", 0.4), ("mean_viewpoint", 0.3)]) {
        assert!(*name == want_name && (value - want).abs() < 1e-12, "{cols:?}");
    }
    // The viewpoint runs stay out of Figure 2's `none` column.
    let fig2 = figure2(&results, &[Shift::None, Shift::Wood]);
    assert_eq!(fig2[0].1[0].1, 0.75);
}

#[test]
fn the_summary_names_the_winner_and_its_binomial_uncertainty_for_one_seed() {
    use egossl::eval::protocol::Protocol;
    use egossl::eval::report::summary;
    let p = Protocol { shifts: vec![Shift::None, Shift::Wood], ..Protocol::quick() };
    let row = |name: &str, shifted: f64| (name.to_owned(), vec![("none".to_owned(), 1.0, 0.0), ("wood".to_owned(), shifted, 0.0), ("mean_shifted".to_owned(), shifted, 0.0)]);
    let text = summary(&vec![row("b", 0.25), row("a", 0.5), row("a_door_head0", 1.0)], &p);
    // 4 episodes x 1 shift x 1 demo count x 1 view: sqrt(0.5 * 0.5 / 4 + 0.25 * 0.75 / 4) = 0.3307.
    assert!(text.contains("**a** wins with 50.0%") && text.contains("25.0 points above b (25.0%)"), "{text}");
    assert!(text.contains("±33.1 points") && text.contains("not a clear win"), "{text}");
    let tie = summary(&vec![row("b", 0.25), row("a", 0.25)], &p);
    assert!(tie.contains("**b**, **a** tie at 25.0%") && tie.contains("does not pick a winner"), "{tie}");
    let zero = summary(&vec![row("b", 0.0), row("a", 0.0)], &p);
    assert!(zero.contains("cannot tell the encoders apart"), "{zero}");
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
fn cached_demos_round_trip_and_a_corrupt_one_is_recorded_again() {
    use egossl::eval::expert::{demo_dir, Demo};
    let dir = tempfile::tempdir().unwrap();
    let mut env = Kitchen::new(64).unwrap();
    let first = Demo::cached(&mut env, dir.path(), 7, &[View::Front], HORIZON).unwrap();
    assert!(first.episode.success);
    assert_eq!(first.frames[0].1.len(), first.actions.len());
    let loaded = Demo::load(&demo_dir(dir.path(), 7)).unwrap();
    assert_eq!(loaded.actions.len(), first.actions.len());
    let max_diff = loaded.actions.iter().zip(&first.actions).flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs())).fold(0.0, f64::max);
    assert!(max_diff < 1e-6, "actions changed on disk by {max_diff}");
    assert_eq!(loaded.frames[0].1.len(), first.frames[0].1.len(), "every frame decodes back");
    std::fs::write(demo_dir(dir.path(), 7).join("front.mp4"), b"not a video").unwrap();
    let again = Demo::cached(&mut env, dir.path(), 7, &[View::Front], HORIZON).unwrap();
    assert_eq!(again.actions.len(), first.actions.len(), "the corrupt demo was not re-recorded");
    assert!(Demo::load(&demo_dir(dir.path(), 7)).is_ok());
}
