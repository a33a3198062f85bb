//! The predictors on the generated models: determinism, the AR decode, the flow sampler's
//! seeding and input sanitizing (`tests/no_alloc.rs` shows `predict` allocates nothing).
//!
//! Nothing here asserts accuracy: `blind eval` and the README report it.

use blind::baselines::{Ctrv, KCtrv};
use blind::kinematics;
use blind::models::{ar_head, encoder, encoder_int8, flow_head_int8};
use blind::predictor::{
    ArModes, ArPredictor, FlowPredictor, InputError, InputIssues, Int8, MAX_CURVATURE,
    MAX_SPEED_MPS, Precision, Tokens, ar_mode_values, curvature_of_bin, history_seed, sanitize,
    speed_of_bin,
};
use blind::types::{Distribution, History, Indicator, IntentModel, MAX_K, STEPS, VehicleType};

/// A gently accelerating left turn with the left indicator on from step 6.
fn history() -> History {
    let mut h = History::default();
    for i in 0..12 {
        h.speed[i] = 12.0 + 0.1 * i as f32;
        h.curvature[i] = 0.002 * i as f32;
        h.indicator[i] = if i >= 6 {
            Indicator::Left
        } else {
            Indicator::Off
        };
    }
    h.vehicle_type = VehicleType::Van;
    h
}

fn predict(m: &mut dyn IntentModel, h: &History, k: usize) -> Distribution {
    let mut d = Distribution::default();
    m.predict(h, k, &mut d);
    d
}

fn bits(d: &Distribution) -> Vec<u32> {
    let mut v: Vec<u32> = d.weights[..d.len].iter().map(|w| w.to_bits()).collect();
    for t in &d.trajectories[..d.len] {
        v.extend(t.iter().flatten().map(|x| x.to_bits()));
    }
    v
}

#[test]
fn ar_is_deterministic_and_weights_follow_mode_prob() {
    let h = history();
    let mut a = ArPredictor::new();
    let d1 = predict(&mut a, &h, 10);
    let mode_prob = a.outputs().mode_prob;
    let d2 = predict(&mut ArPredictor::new(), &h, 10);
    assert_eq!(bits(&d1), bits(&d2));
    assert_eq!(d1.len, 10);
    assert_eq!(d1.weights, mode_prob);
    assert!(
        d1.weights.windows(2).all(|w| w[0] >= w[1]),
        "{:?}",
        d1.weights
    );
    assert!(d1.weights.iter().all(|&w| (0.0..=1.0).contains(&w)));
    assert!(d1.weights.iter().sum::<f32>() <= 1.0 + 1e-5);
    // Top-k is a prefix of top-10.
    let d5 = predict(&mut a, &h, 5);
    assert_eq!(d5.len, 5);
    assert_eq!(d5.trajectories[..5], d1.trajectories[..5]);
    assert_eq!(d5.weights[..5], d1.weights[..5]);
    assert_eq!(predict(&mut a, &h, 99).len, MAX_K);
    assert_eq!(predict(&mut a, &h, 0).len, 0);
}

#[test]
fn ar_bins_become_waypoints_through_integrate() {
    let h = history();
    // Run the generated modules by hand.
    let mut ea = Box::new(encoder::Arena::new());
    let mut ei = Box::new(encoder::Inputs::zeroed());
    let mut eo = Box::new(encoder::Outputs::zeroed());
    ei.speed = h.speed;
    ei.curvature = h.curvature;
    ei.indicator = h.indicator.map(Indicator::code);
    ei.vehicle_type = [h.vehicle_type.code()];
    encoder::run(&mut ea, &ei, &mut eo);
    let mut aa = Box::new(ar_head::Arena::new());
    let mut ai = Box::new(ar_head::Inputs::zeroed());
    let mut ao = Box::new(ar_head::Outputs::zeroed());
    ai.tokens = eo.tokens;
    ar_head::run(&mut aa, &ai, &mut ao);

    let modes = ArModes {
        mode_prob: ao.mode_prob,
        speed_bin: ao.speed_bin,
        curvature_bin: ao.curvature_bin,
    };
    let mut a = ArPredictor::new();
    let d = predict(&mut a, &h, 10);
    assert_eq!(*a.outputs(), modes);
    for m in 0..10 {
        let (speed, curvature) = ar_mode_values(&modes, m);
        for j in 0..STEPS {
            let (sb, cb) = (ao.speed_bin[m * STEPS + j], ao.curvature_bin[m * STEPS + j]);
            assert!((0..64).contains(&sb) && (0..256).contains(&cb));
            assert_eq!(speed[j], (sb as f32 + 0.5) * 40.0 / 64.0);
            assert_eq!(
                curvature[j],
                ar_head::meta::CURVATURE_BIN_CENTERS[cb as usize]
            );
        }
        let mut want = [[0.0; 2]; STEPS];
        kinematics::integrate(&speed, &curvature, &mut want);
        assert_eq!(d.trajectories[m], want, "mode {m}");
    }
}

#[test]
fn bin_tables_clamp_out_of_range_indices() {
    assert_eq!(speed_of_bin(-3), speed_of_bin(0));
    assert_eq!(speed_of_bin(1000), speed_of_bin(63));
    assert_eq!(curvature_of_bin(256), curvature_of_bin(255));
    assert!(curvature_of_bin(0) < -0.24 && curvature_of_bin(255) > 0.24);
    // Curvature centres are symmetric about 0 and finest near it.
    let c = ar_head::meta::CURVATURE_BIN_CENTERS;
    assert!((c[127] + c[128]).abs() < 1e-7);
    assert!(c[128] - c[127] < c[255] - c[254]);
}

#[test]
fn flow_depends_only_on_history_and_seed() {
    let h = history();
    let d1 = predict(&mut FlowPredictor::new(7), &h, 10);
    let mut f = FlowPredictor::new(7);
    let _ = predict(&mut f, &History::default(), 10); // a call in between changes nothing
    let d2 = predict(&mut f, &h, 10);
    assert_eq!(bits(&d1), bits(&d2));
    assert_eq!(d1.len, 10);
    assert!(d1.weights.iter().all(|&w| w == 0.1));
    assert!(
        d1.trajectories
            .iter()
            .flatten()
            .flatten()
            .all(|x| x.is_finite())
    );

    let d3 = predict(&mut FlowPredictor::new(8), &h, 10);
    assert_eq!(
        d1.trajectories[0], d3.trajectories[0],
        "candidate 0 has a zero base"
    );
    for c in 1..10 {
        assert_ne!(d1.trajectories[c], d3.trajectories[c], "candidate {c}");
    }
    // Top-k is a prefix of top-10, with weights 1/k.
    let d4 = predict(&mut f, &h, 4);
    assert_eq!(d4.len, 4);
    assert_eq!(d4.trajectories[..4], d1.trajectories[..4]);
    assert!(d4.weights[..4].iter().all(|&w| w == 0.25));
}

#[test]
fn flow_bases_are_zero_then_standard_normal() {
    let mut x = [1.0; 200];
    FlowPredictor::bases(3, &mut x);
    assert!(x[..20].iter().all(|&v| v == 0.0));
    let rest = &x[20..];
    let mean = rest.iter().sum::<f32>() / rest.len() as f32;
    let var = rest.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / rest.len() as f32;
    assert!(
        mean.abs() < 0.25 && (0.6..1.5).contains(&var),
        "{mean} {var}"
    );
    let mut y = [0.0; 200];
    FlowPredictor::bases(3, &mut y);
    assert_eq!(x, y);
}

/// Each history gets bases of its own, a function of the seed and of the history the encoder
/// sees (after sanitising): a change of any one input value changes them.
#[test]
fn flow_bases_follow_the_seed_and_the_sanitised_history() {
    let h = history();
    let key = history_seed(7, &h);
    assert_eq!(key, history_seed(7, &h));
    let mut changed = vec![history_seed(8, &h)];
    for i in [0, 11] {
        let mut g = h;
        g.speed[i] = f32::from_bits(g.speed[i].to_bits() + 1);
        changed.push(history_seed(7, &g));
        let mut g = h;
        g.curvature[i] = -g.curvature[i] - 1e-6;
        changed.push(history_seed(7, &g));
        let mut g = h;
        g.indicator[i] = Indicator::Right;
        changed.push(history_seed(7, &g));
    }
    let mut g = h;
    g.vehicle_type = VehicleType::Car;
    changed.push(history_seed(7, &g));
    for (n, k) in changed.iter().enumerate() {
        assert_ne!(*k, key, "change {n}");
    }

    // The predictor hashes what the encoder sees: a NaN speed and the sample that replaces
    // it give the same candidates.
    let mut bad = h;
    bad.speed[5] = f32::NAN;
    let (fixed, issues) = sanitize(&bad);
    assert_eq!(issues.non_finite_speed, 1);
    let mut f = FlowPredictor::new(7);
    assert_eq!(
        bits(&predict(&mut f, &bad, 10)),
        bits(&predict(&mut f, &fixed, 10))
    );
    // Two histories, two sets of bases: candidate 0 (zero base) depends on the history only
    // through the encoder, the others also through their bases.
    let (mut xa, mut xb) = ([0.0; 200], [0.0; 200]);
    FlowPredictor::bases(history_seed(7, &h), &mut xa);
    FlowPredictor::bases(history_seed(7, &fixed), &mut xb);
    assert_eq!(xa[..20], xb[..20]);
    assert!(xa[20..].iter().zip(&xb[20..]).all(|(a, b)| a != b));
}

/// The base scale multiplies the Gaussian bases exactly (1 gives the default bits), leaves
/// candidate 0 alone, spreads the others, and is refused outside (0, 4].
#[test]
fn flow_base_scale_scales_the_bases_and_spreads_the_candidates() {
    let (mut x, mut y, mut z) = ([0.0; 200], [0.0; 200], [0.0; 200]);
    FlowPredictor::bases(3, &mut x);
    FlowPredictor::bases_scaled(3, 1.0, &mut y);
    FlowPredictor::bases_scaled(3, 2.0, &mut z);
    assert_eq!(x.map(f32::to_bits), y.map(f32::to_bits));
    assert_eq!(x.map(|v| (2.0 * v).to_bits()), z.map(f32::to_bits));

    let h = history();
    let mut f = FlowPredictor::new(7);
    assert_eq!(f.base_scale(), 1.0);
    for bad in [0.0, -1.0, 4.5, f32::NAN, f32::INFINITY] {
        assert!(!f.set_base_scale(bad), "{bad}");
        assert_eq!(f.base_scale(), 1.0);
    }
    assert!(f.set_base_scale(1.0));
    let d1 = predict(&mut FlowPredictor::new(7), &h, 10);
    assert_eq!(bits(&predict(&mut f, &h, 10)), bits(&d1));
    assert!(f.set_base_scale(1.5));
    let wide = predict(&mut f, &h, 10);
    assert_eq!(wide.trajectories[0], d1.trajectories[0], "zero base");
    // Mean distance of the final points to their centroid.
    let spread = |d: &Distribution| {
        let ends: Vec<[f32; 2]> = d.trajectories[..10].iter().map(|t| t[STEPS - 1]).collect();
        let c = ends
            .iter()
            .fold([0.0f32; 2], |a, e| [a[0] + e[0] / 10.0, a[1] + e[1] / 10.0]);
        ends.iter()
            .map(|e| ((e[0] - c[0]).powi(2) + (e[1] - c[1]).powi(2)).sqrt())
            .sum::<f32>()
            / 10.0
    };
    assert!(
        spread(&wide) > spread(&d1),
        "{} vs {}",
        spread(&wide),
        spread(&d1)
    );
    assert!(Precision::F32.flow_scaled(7, 0.0).is_none());
    let mut g = Precision::F32.flow_scaled(7, 1.5).unwrap();
    assert_eq!(bits(&predict(g.as_mut(), &h, 10)), bits(&wide));
}

#[test]
fn sanitize_fixes_and_counts() {
    let h = history();
    assert_eq!(sanitize(&h), (h, InputIssues::default()));
    assert!(InputIssues::default().is_clean());

    let mut bad = h;
    bad.speed[0] = f32::NAN; // no earlier sample: takes the next finite one
    bad.speed[5] = f32::INFINITY; // takes speed[4]
    bad.speed[6] = -1.0;
    bad.speed[7] = 300.0;
    bad.curvature[3] = f32::NEG_INFINITY;
    bad.curvature[9] = 0.9;
    bad.curvature[10] = -2.0;
    let (s, issues) = sanitize(&bad);
    assert_eq!(
        issues,
        InputIssues {
            non_finite_speed: 2,
            non_finite_curvature: 1,
            negative_speed: 1,
            excessive_speed: 1,
            curvature_clamped: 2,
        }
    );
    assert!(!issues.is_clean());
    assert_eq!(s.speed[0], h.speed[1]);
    assert_eq!(s.speed[5], h.speed[4]);
    assert_eq!((s.speed[6], s.speed[7]), (0.0, MAX_SPEED_MPS));
    assert_eq!(s.curvature[3], h.curvature[2]);
    assert_eq!(
        (s.curvature[9], s.curvature[10]),
        (MAX_CURVATURE, -MAX_CURVATURE)
    );
    assert_eq!(s.speed[11], h.speed[11]);

    let mut all_nan = h;
    all_nan.speed = [f32::NAN; 12];
    assert_eq!(sanitize(&all_nan).0.speed, [0.0; 12]);
}

#[test]
fn predictors_see_the_sanitized_history() {
    let h = history();
    let mut bad = h;
    bad.speed[3] = f32::NAN;
    bad.curvature[11] = 1.0;
    let (clean, _) = sanitize(&bad);
    for m in [
        &mut ArPredictor::new() as &mut dyn IntentModel,
        &mut FlowPredictor::new(1),
        &mut ArPredictor::<Int8>::default(),
        &mut Ctrv,
        &mut KCtrv,
    ] {
        let a = predict(m, &bad, 10);
        let b = predict(m, &clean, 10);
        assert_eq!(bits(&a), bits(&b), "{}", m.name());
        assert!(
            a.trajectories
                .iter()
                .flatten()
                .flatten()
                .all(|x| x.is_finite())
        );
    }
}

#[test]
fn from_codes_rejects_out_of_range_codes() {
    let h = history();
    let ind = h.indicator.map(Indicator::code);
    assert_eq!(History::from_codes(h.speed, h.curvature, ind, 1), Ok(h));
    let mut bad = ind;
    bad[4] = 3;
    assert_eq!(
        History::from_codes(h.speed, h.curvature, bad, 1),
        Err(InputError::Indicator { step: 4, code: 3 })
    );
    let e = History::from_codes(h.speed, h.curvature, ind, -1).unwrap_err();
    assert_eq!(e, InputError::VehicleType { code: -1 });
    assert!(e.to_string().contains("vehicle_type = -1"));
}

/// The int8 predictors run the int8 modules: the flow candidates are `flow_head_int8::sample`
/// of `encoder_int8`'s tokens, scaled, bit for bit; both builds are deterministic and stay
/// close to each other.
#[test]
fn int8_predictors_run_the_int8_modules() {
    let h = history();
    let mut ea = Box::new(encoder_int8::Arena::new());
    let mut ei = Box::new(encoder_int8::Inputs::zeroed());
    let mut eo = Box::new(encoder_int8::Outputs::zeroed());
    ei.speed = h.speed;
    ei.curvature = h.curvature;
    ei.indicator = h.indicator.map(Indicator::code);
    ei.vehicle_type = [h.vehicle_type.code()];
    encoder_int8::run(&mut ea, &ei, &mut eo);
    let tokens: Box<Tokens> = Box::new(eo.tokens);
    let mut bases = [0.0; 200];
    FlowPredictor::bases(history_seed(5, &sanitize(&h).0), &mut bases);
    let mut x = [0.0; 200];
    flow_head_int8::sample(
        &mut Box::new(flow_head_int8::Arena::new()),
        &tokens,
        &bases,
        &mut x,
    );

    let mut f8 = Precision::Int8.flow(5);
    let d8 = predict(f8.as_mut(), &h, 10);
    let scale = flow_head_int8::meta::TRAJ_SCALE;
    for c in 0..10 {
        for j in 0..STEPS {
            let i = (c * STEPS + j) * 2;
            assert_eq!(
                d8.trajectories[c][j],
                [x[i] * scale[0], x[i + 1] * scale[1]]
            );
        }
    }
    assert_eq!(bits(&d8), bits(&predict(f8.as_mut(), &h, 10)));
    let d32 = predict(&mut FlowPredictor::new(5), &h, 10);
    assert_ne!(
        bits(&d8),
        bits(&d32),
        "the int8 build is a different computation"
    );
    let shift = (0..10)
        .map(|c| {
            let (a, b) = (
                d8.trajectories[c][STEPS - 1],
                d32.trajectories[c][STEPS - 1],
            );
            (a[0] - b[0]).hypot(a[1] - b[1])
        })
        .fold(0.0f32, f32::max);
    assert!(shift < 0.5, "int8 vs f32 final waypoint: {shift} m");

    let mut a8 = ArPredictor::<Int8>::default();
    let d = predict(&mut a8, &h, 10);
    assert_eq!(
        bits(&d),
        bits(&predict(Precision::Int8.ar().as_mut(), &h, 10))
    );
    assert_eq!(d.weights, a8.outputs().mode_prob);
    let p32 = predict(&mut ArPredictor::new(), &h, 10).weights;
    for (p8, p32) in d.weights.iter().zip(p32) {
        assert!(
            (p8 - p32).abs() < 0.05,
            "mode probabilities {:?} vs {p32:?}",
            d.weights
        );
    }
    assert_eq!(Precision::from_name("int8"), Some(Precision::Int8));
    assert_eq!(Precision::F32.name(), "f32");
}
