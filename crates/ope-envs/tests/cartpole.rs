//! Cart-pole swing-up against SPEC §4: a hand-computed step, the force scaling and clipping,
//! mirror symmetry, energy conservation with a small time step, the out-of-bounds penalty, the
//! initial-state box, and bad actions and constants.

use std::f64::consts::PI;

use ope_core::testing::GaussianPolicy;
use ope_core::{Environment, rollout, seeding::rng_for};
use ope_envs::{CartPoleSwingUp, CartPoleSwingUpConfig, Error};
use rand::RngExt;

fn close(found: f64, expected: f64, tolerance: f64) {
    assert!(
        (found - expected).abs() <= tolerance,
        "found {found}, expected {expected}"
    );
}

#[test]
fn one_step_by_hand() {
    // State x = 0.5, ẋ = −1, θ = 2, θ̇ = 1.5; action 0.3, so F = clip(10·0.3) = 3.
    // M = 1.1, m l = 0.05, J = 0.0084167 + 0.1·0.25 = 0.0334167.
    // sin 2 = 0.909297426825682, cos 2 = −0.416146836547142.
    // F − m l θ̇² sin θ = 3 − 0.05·2.25·0.909297 = 2.897704039482111.
    // θ̈ numerator: m g l sin θ + m l cos θ·2.897704/M
    //   = 0.5·0.909297 + 0.05·(−0.416147)·2.634276 = 0.454649 − 0.054812 = 0.399836424;
    // denominator: J − (m l)² cos² θ / M = 0.0334167 − 0.0025·0.173178/1.1 = 0.033023113;
    // θ̈ = 12.107774982074668.
    // ẍ = (2.897704 + 0.05·(−0.416147)·12.107775)/1.1 = 2.645773/1.1 = 2.405248569692146.
    // Semi-implicit Euler, h = 0.05: ẋ' = −1 + 0.05·2.405249 = −0.879737571515393,
    // θ̇' = 1.5 + 0.05·12.107775 = 2.105388749103733, x' = 0.5 + 0.05·ẋ' = 0.456013121424230,
    // θ' = 2 + 0.05·θ̇' = 2.105269437455187; reward cos θ' = −0.509387702310526.
    let cartpole = CartPoleSwingUp::default();
    let mut state = [0.5, -1.0, 2.0, 1.5];
    let transition = cartpole
        .step(&mut state, &[0.3], &mut rng_for(0, &[]))
        .unwrap();
    let expected = [
        0.456_013_121_424_230_34,
        -0.879_737_571_515_392_7,
        2.105_269_437_455_186_6,
        2.105_388_749_103_733_3,
    ];
    for (found, expected) in state.into_iter().zip(expected) {
        close(found, expected, 1e-12);
    }
    close(transition.reward, -0.509_387_702_310_526_4, 1e-12);
    assert!(!transition.terminated);
}

#[test]
fn the_action_is_scaled_by_ten_and_clipped_at_ten_newtons() {
    let cartpole = CartPoleSwingUp::default();
    assert_eq!(cartpole.force(0.3), 3.0);
    assert_eq!(cartpole.force(2.0), 10.0);
    assert_eq!(cartpole.force(-7.0), -10.0);
    let step = |action: f64| {
        let mut state = [0.0, 0.0, PI, 0.0];
        cartpole
            .step(&mut state, &[action], &mut rng_for(0, &[]))
            .unwrap();
        state
    };
    assert_eq!(step(1.0), step(25.0));
    assert_ne!(step(0.5), step(1.0));
}

#[test]
fn negated_state_and_actions_give_the_negated_trajectory() {
    // The equations are odd in (x, ẋ, θ, θ̇, F): sin is odd, cos even. IEEE arithmetic commutes
    // with negation, so only sin/cos could break exactness; allow 1e-12.
    let cartpole = CartPoleSwingUp::default();
    let mut rng = rng_for(2, &[]);
    for _ in 0..20 {
        let mut state = cartpole.reset(&mut rng);
        let mut mirrored = state.map(|v| -v);
        for _ in 0..cartpole.horizon() {
            let action = 2.0 * rng.random::<f64>() - 1.0;
            let transition = cartpole.step(&mut state, &[action], &mut rng).unwrap();
            let mirrored_transition = cartpole.step(&mut mirrored, &[-action], &mut rng).unwrap();
            for (a, b) in state.iter().zip(&mirrored) {
                close(*b, -*a, 1e-12 * (1.0 + a.abs()));
            }
            close(mirrored_transition.reward, transition.reward, 1e-12);
            assert_eq!(mirrored_transition.terminated, transition.terminated);
            if transition.terminated {
                break;
            }
        }
    }
}

/// The largest |E(t) − E(0)| over 2.5 s (the horizon's 50 steps of 0.05 s) of free motion
/// (F = 0) integrated with time step `h`, from a swinging state.
fn energy_drift(h: f64) -> f64 {
    let config = CartPoleSwingUpConfig {
        time_step: h,
        ..CartPoleSwingUpConfig::default()
    };
    let cartpole = CartPoleSwingUp::new(config).unwrap();
    let mut state = [0.0, 0.2, PI - 1.0, 2.5];
    let start = cartpole.mechanical_energy(&state);
    let mut max_drift: f64 = 0.0;
    for _ in 0..(2.5 / h).round() as usize {
        let transition = cartpole
            .step(&mut state, &[0.0], &mut rng_for(0, &[]))
            .unwrap();
        assert!(!transition.terminated);
        max_drift = max_drift.max((cartpole.mechanical_energy(&state) - start).abs());
    }
    // The run really moved: the pole swung through the bottom, from θ = π − 1 past π + 1.
    assert!(state[2] > PI + 1.0, "{state:?}");
    max_drift
}

#[test]
fn with_no_force_and_a_small_time_step_energy_is_conserved() {
    // Semi-implicit Euler conserves the energy up to an error first order in h. With h = 1e-4
    // (25,000 steps) the drift must stay below 5e-4 J, against an energy scale m g l = 0.5 J
    // and a starting kinetic energy of about 0.14 J (measured: 1.1e-4 J; 6e-2 J with the
    // default h = 0.05). Wrong equations of motion would not conserve the energy as h → 0; the
    // ratio of drifts at h = 1e-3 and 1e-4 must be about 10 (measured 10.01).
    let small = energy_drift(1e-4);
    assert!(small < 5e-4, "energy drift {small}");
    let ratio = energy_drift(1e-3) / small;
    assert!((8.0..12.0).contains(&ratio), "drift ratio {ratio}");
}

#[test]
fn leaving_the_track_ends_the_episode_with_the_penalty() {
    let cartpole = CartPoleSwingUp::default();
    let mut rng = rng_for(0, &[]);
    // x' = 2.99 + 0.05·(2 + 0.05·ẍ) > 3 whatever the small ẍ here.
    for sign in [1.0, -1.0] {
        let mut state = [sign * 2.99, sign * 2.0, 0.0, 0.0];
        let transition = cartpole.step(&mut state, &[0.0], &mut rng).unwrap();
        assert!(state[0].abs() > 3.0);
        assert_eq!(transition.reward, -100.0);
        assert!(transition.terminated);
    }
    // Just inside the track the reward is cos θ and the episode continues.
    let mut state = [2.9, 0.0, 0.0, 0.0];
    let transition = cartpole.step(&mut state, &[0.0], &mut rng).unwrap();
    assert_eq!((transition.reward, transition.terminated), (1.0, false));
    // The penalty is a parameter, and a roll-out stops at the first step outside.
    let config = CartPoleSwingUpConfig {
        out_of_bounds_reward: -7.0,
        initial_low: [2.95, 3.0, 0.0, 0.0],
        initial_high: [2.95, 3.0, 0.0, 0.0],
        ..CartPoleSwingUpConfig::default()
    };
    let cartpole = CartPoleSwingUp::new(config).unwrap();
    let policy = GaussianPolicy {
        mean: 0.0,
        std: 1.0,
    };
    let trajectory = rollout(&cartpole, &policy, &mut rng, &mut ()).unwrap();
    assert_eq!(trajectory.len(), 1);
    assert!(trajectory.terminated);
    assert_eq!(trajectory.discounted_return(1.0), -7.0);
}

#[test]
fn initial_states_fill_the_spec_box() {
    let cartpole = CartPoleSwingUp::default();
    let mut rng = rng_for(6, &[]);
    let half_widths = [1.0, 2.0, 1.0, 3.0];
    let centres = [0.0, 0.0, PI, 0.0];
    let mut extremes = [0.0f64; 4];
    for _ in 0..10_000 {
        let state = cartpole.reset(&mut rng);
        for i in 0..4 {
            let offset = (state[i] - centres[i]) / half_widths[i];
            assert!((-1.0..1.0).contains(&offset), "{state:?}");
            extremes[i] = extremes[i].max(offset.abs());
        }
    }
    // With 10,000 uniform draws the largest |offset| is below 0.999 with probability 0.999^10000
    // = 5e-5 per component; the seed is fixed.
    assert!(extremes.iter().all(|&e| e > 0.999), "{extremes:?}");
    assert_eq!(
        cartpole.observe(&[1.0, 2.0, 3.0, 4.0]),
        [1.0, 2.0, 3.0, 4.0]
    );
    assert_eq!((cartpole.horizon(), cartpole.discount()), (50, 1.0));
}

#[test]
fn non_finite_actions_are_invalid_and_leave_the_state_alone() {
    let cartpole = CartPoleSwingUp::default();
    for action in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut state = [0.1, 0.2, 0.3, 0.4];
        let error = cartpole
            .step(&mut state, &[action], &mut rng_for(0, &[]))
            .unwrap_err();
        assert!(
            matches!(error, ope_core::Error::InvalidAction { .. }),
            "{error}"
        );
        assert_eq!(state, [0.1, 0.2, 0.3, 0.4]);
    }
}

#[test]
fn bad_constants_are_errors() {
    let bad = |edit: fn(&mut CartPoleSwingUpConfig)| {
        let mut config = CartPoleSwingUpConfig::default();
        edit(&mut config);
        match CartPoleSwingUp::new(config) {
            Err(Error::InvalidParameter { name, .. }) => name,
            other => panic!("expected an invalid parameter, got {other:?}"),
        }
    };
    assert_eq!(bad(|c| c.horizon = 0), "horizon");
    assert_eq!(bad(|c| c.time_step = 0.0), "time_step");
    assert_eq!(bad(|c| c.time_step = f64::NAN), "time_step");
    assert_eq!(bad(|c| c.cart_mass = -1.0), "cart_mass");
    assert_eq!(bad(|c| c.pole_inertia = -0.1), "pole_inertia");
    assert_eq!(bad(|c| c.gravity = f64::INFINITY), "gravity");
    assert_eq!(bad(|c| c.max_force = -1.0), "max_force");
    assert_eq!(bad(|c| c.position_limit = 0.0), "position_limit");
    assert_eq!(
        bad(|c| c.out_of_bounds_reward = f64::NAN),
        "out_of_bounds_reward"
    );
    assert_eq!(bad(|c| c.discount = -0.5), "discount");
    assert_eq!(bad(|c| c.initial_low[2] = 10.0), "initial_low");
    assert_eq!(bad(|c| c.initial_high[0] = f64::NAN), "initial_high");
    assert!(CartPoleSwingUp::new(CartPoleSwingUpConfig::default()).is_ok());
}
