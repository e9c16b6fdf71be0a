//! The acrobot against SPEC §4: a hand-computed step (two substeps), the torque scaling and
//! clipping, the sign of the torque, mirror symmetry, energy conservation with a small time
//! step, the reward upright and hanging, observations, the initial-state distribution, and bad
//! actions and constants.

use std::f64::consts::PI;

use ope_core::{Environment, seeding::rng_for};
use ope_envs::{Acrobot, AcrobotConfig, Error};
use rand::RngExt;

fn close(found: f64, expected: f64, tolerance: f64) {
    assert!(
        (found - expected).abs() <= tolerance,
        "found {found}, expected {expected}"
    );
}

#[test]
fn one_step_by_hand() {
    // State θ1 = 0.3, θ2 = −0.2, θ̇1 = 0.5, θ̇2 = −1; action 0.4, so τ = clip(50·0.4) = 20.
    // Constants m1 = m2 = 0.5, l1 = 1, lc1 = lc2 = 0.5, I1 = I2 = 0.0420833, g = 10.
    // Substep 1 (dt = 0.01), cos θ2 = 0.980067, sin θ2 = −0.198669:
    //   d1 = 0.5·0.25 + 0.5·(1 + 0.25 + 2·0.5·0.980067) + 2·0.0420833 = 1.324199888920621
    //   d2 = 0.5·(0.25 + 0.5·0.980067) + 0.0420833 = 0.412099944460310
    //   ϕ2 = 0.5·0.5·10·sin(0.1) = 0.249583541617070
    //   ϕ1 = −0.25·1·(−0.198669) − 2·0.25·(−1)·0.5·(−0.198669) + (0.25 + 0.5)·10·sin 0.3 + ϕ2
    //      = 0.049667 − 0.049667 + 2.216402 + 0.249584 = 2.465985091577117
    //   θ̈2 = (20 + d2/d1·ϕ1 − 0.25·0.25·(−0.198669) − ϕ2) / (0.125 + 0.0420833 − d2²/d1)
    //      = (20 + 0.767430 + 0.012417 − 0.249584) / 0.038836 = 528.6534404145613
    //   θ̈1 = −(d2·θ̈2 + ϕ1)/d1 = −166.38276469329713
    //   θ̇1 = 0.5 − 1.663828 = −1.163827646932971, θ̇2 = −1 + 5.286534 = 4.286534404145613,
    //   θ1 = 0.3 + 0.01·θ̇1 = 0.288361723530670, θ2 = −0.2 + 0.01·θ̇2 = −0.157134655958544.
    // Substep 2 from there: d1 = 1.328006465781388, d2 = 0.414003232890694,
    //   ϕ1 = 2.788493114910148, ϕ2 = 0.327126895412947,
    //   θ̈1 = −170.97739394688432, θ̈2 = 541.7121745235652,
    //   θ̇1 = −2.873601586401815, θ̇2 = 9.703656149381263,
    //   θ1 = 0.259625707666652, θ2 = −0.060098094464731.
    // Tip: φ1 = 0.259626, φ2 = 0.199528: (sin φ1 + sin φ2, −cos φ1 − cos φ2)
    //   = (0.454925, −1.946646); reward −‖(0.454925, −3.946646)‖ = −3.972779267703043.
    // (The same arithmetic in double precision, in Python, gave the digits below.)
    let acrobot = Acrobot::default();
    let mut state = [0.3, -0.2, 0.5, -1.0];
    let transition = acrobot
        .step(&mut state, &[0.4], &mut rng_for(0, &[]))
        .unwrap();
    let expected = [
        0.259_625_707_666_652_16,
        -0.060_098_094_464_731_23,
        -2.873_601_586_401_814_5,
        9.703_656_149_381_263,
    ];
    for (found, expected) in state.into_iter().zip(expected) {
        close(found, expected, 1e-11);
    }
    close(transition.reward, -3.972_779_267_703_043_3, 1e-12);
    assert!(!transition.terminated);
    let observation = acrobot.observe(&state);
    let expected_observation = [
        0.256_718_821_532_943_1,
        0.966_486_133_718_811_8,
        -2.873_601_586_401_814_5,
        0.198_206_338_133_209_7,
        0.980_160_317_256_225_1,
        6.830_054_562_979_448_5,
    ];
    for (found, expected) in observation.into_iter().zip(expected_observation) {
        close(found, expected, 1e-11);
    }
}

#[test]
fn the_torque_is_scaled_by_fifty_clipped_at_fifty_and_a_positive_torque_bends_the_elbow_up() {
    let acrobot = Acrobot::default();
    assert_eq!(acrobot.torque(0.4), 20.0);
    assert_eq!(acrobot.torque(3.0), 50.0);
    assert_eq!(acrobot.torque(-1.5), -50.0);
    let step = |action: f64| {
        let mut state = [0.0; 4];
        acrobot
            .step(&mut state, &[action], &mut rng_for(0, &[]))
            .unwrap();
        state
    };
    assert_eq!(step(1.0), step(8.0));
    // From rest hanging down, a positive torque increases θ2 and, by reaction, decreases θ1.
    let state = step(0.1);
    assert!(state[1] > 0.0 && state[3] > 0.0, "{state:?}");
    assert!(state[0] < 0.0 && state[2] < 0.0, "{state:?}");
}

#[test]
fn negated_angles_velocities_and_torques_give_the_negated_trajectory() {
    // The equations are odd in (θ1, θ2, θ̇1, θ̇2, τ) (the gravity terms are written with sin, so
    // this holds in floating point too); rewards are even. Allow 1e-12 for sin and cos.
    let acrobot = Acrobot::default();
    let mut rng = rng_for(2, &[]);
    for _ in 0..20 {
        let mut state: [f64; 4] = std::array::from_fn(|_| 2.0 * rng.random::<f64>() - 1.0);
        let mut mirrored = state.map(|v| -v);
        for _ in 0..acrobot.horizon() {
            let action = 2.0 * rng.random::<f64>() - 1.0;
            let transition = acrobot.step(&mut state, &[action], &mut rng).unwrap();
            let mirrored_transition = acrobot.step(&mut mirrored, &[-action], &mut rng).unwrap();
            for (a, b) in state.iter().zip(&mirrored) {
                close(*b, -*a, 1e-12 * (1.0 + a.abs()));
            }
            close(mirrored_transition.reward, transition.reward, 1e-12);
            // Observations: sines and velocities flip, cosines stay.
            let (o, m) = (acrobot.observe(&state), acrobot.observe(&mirrored));
            for i in 0..6 {
                let sign = if i == 1 || i == 4 { 1.0 } else { -1.0 };
                close(m[i], sign * o[i], 1e-12 * (1.0 + o[i].abs()));
            }
        }
    }
}

/// The largest |E(t) − E(0)| over the horizon's 50 actions of free motion (τ = 0), each action
/// integrated in `substeps` substeps of 0.02 s / `substeps`, from a swinging state.
fn energy_drift(substeps: usize) -> f64 {
    let config = AcrobotConfig {
        substep_time: 0.02 / substeps as f64,
        substeps,
        ..AcrobotConfig::default()
    };
    let acrobot = Acrobot::new(config).unwrap();
    let mut state = [1.0, -0.5, 0.5, 1.0];
    let start = acrobot.mechanical_energy(&state);
    let mut max_drift: f64 = 0.0;
    for _ in 0..acrobot.horizon() {
        acrobot
            .step(&mut state, &[0.0], &mut rng_for(0, &[]))
            .unwrap();
        max_drift = max_drift.max((acrobot.mechanical_energy(&state) - start).abs());
    }
    // The run really moved: the shoulder swung from 1 to below 0.
    assert!(state[0] < 0.0, "{state:?}");
    max_drift
}

#[test]
fn with_no_torque_and_a_small_time_step_energy_is_conserved() {
    // Semi-implicit Euler conserves the energy up to an error first order in the substep.
    // With substeps of 1e-4 s (200 per action) the drift over the horizon must stay below
    // 5e-3 J, against an energy of −5.8 J and a range of potential energy of ±7.5 J (measured:
    // 1.3e-3 J; 0.13 J with the default 0.01 s substeps). Wrong equations would not conserve
    // the energy as the step shrinks; the ratio of drifts at 1e-3 and 1e-4 s must be about 10
    // (measured 10.03).
    let small = energy_drift(200);
    assert!(small < 5e-3, "energy drift {small}");
    let ratio = energy_drift(20) / small;
    assert!((8.0..12.0).contains(&ratio), "drift ratio {ratio}");
}

#[test]
fn the_reward_is_zero_upright_and_minus_four_hanging() {
    let acrobot = Acrobot::default();
    // Hanging: tip (0, −2), 4 below the target (0, 2).
    assert_eq!(acrobot.reward(&[0.0, 0.0, 0.0, 0.0]), -4.0);
    // Upright: θ1 = π, θ2 = 0 puts the tip at (2 sin π, 2) = (2.4e-16, 2).
    close(acrobot.reward(&[PI, 0.0, 0.0, 0.0]), 0.0, 1e-15);
    close(acrobot.reward(&[-PI, 0.0, 0.0, 0.0]), 0.0, 1e-15);
    // Link 1 horizontal (φ1 = π/2), link 2 hanging (φ2 = 0): tip (1, −1), distance √(1 + 9).
    close(
        acrobot.reward(&[PI / 2.0, -PI / 2.0, 0.0, 0.0]),
        -(10f64).sqrt(),
        1e-15,
    );
    // Steps report the reward of the state after the action: at rest, hanging, no torque, the
    // acrobot stays put and earns −4; balanced upright it stays (nearly) put and earns 0.
    let mut state = [0.0; 4];
    let transition = acrobot
        .step(&mut state, &[0.0], &mut rng_for(0, &[]))
        .unwrap();
    assert_eq!((transition.reward, transition.terminated), (-4.0, false));
    let mut state = [PI, 0.0, 0.0, 0.0];
    let transition = acrobot
        .step(&mut state, &[0.0], &mut rng_for(0, &[]))
        .unwrap();
    close(transition.reward, 0.0, 1e-12);
}

#[test]
fn initial_absolute_angles_and_velocities_are_small_independent_normals() {
    // φ1, φ2 ~ N(0, 0.1²) and φ̇1, φ̇2 ~ N(0, 0.01²): the relative angle θ2 = φ2 − φ1 then has
    // deviation 0.1·√2. With 40,000 draws a sample deviation has relative standard error
    // 1/√(2·40000) = 0.35%, and a correlation standard error 0.5%; the bounds are ten of those,
    // and the seed is fixed.
    let acrobot = Acrobot::default();
    let mut rng = rng_for(8, &[]);
    let n = 40_000;
    let mut sums = [0.0f64; 6];
    for _ in 0..n {
        let state = acrobot.reset(&mut rng);
        let [theta1, theta2, dtheta1, dtheta2] = state;
        let (phi2, dphi2) = (theta1 + theta2, dtheta1 + dtheta2);
        for (sum, value) in sums.iter_mut().zip([theta1, phi2, dtheta1, dphi2, theta2]) {
            *sum += value * value;
        }
        sums[5] += theta1 * phi2;
    }
    let deviation = |i: usize| (sums[i] / n as f64).sqrt();
    for (i, expected) in [
        (0, 0.1),
        (1, 0.1),
        (2, 0.01),
        (3, 0.01),
        (4, 0.1 * 2f64.sqrt()),
    ] {
        close(deviation(i) / expected, 1.0, 0.035);
    }
    let correlation = sums[5] / n as f64 / (deviation(0) * deviation(1));
    assert!(correlation.abs() < 0.05, "corr(φ1, φ2) = {correlation}");
}

#[test]
fn observations_are_sines_cosines_and_velocities_of_the_absolute_angles() {
    let acrobot = Acrobot::default();
    let observation = acrobot.observe(&[0.5, 0.25, -1.0, 3.0]);
    let expected = [
        0.5f64.sin(),
        0.5f64.cos(),
        -1.0,
        0.75f64.sin(),
        0.75f64.cos(),
        2.0,
    ];
    assert_eq!(observation, expected);
    assert_eq!((acrobot.horizon(), acrobot.discount()), (50, 1.0));
}

#[test]
fn non_finite_actions_are_invalid_and_leave_the_state_alone() {
    let acrobot = Acrobot::default();
    for action in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let mut state = [0.1, 0.2, 0.3, 0.4];
        let error = acrobot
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
    let bad = |edit: fn(&mut AcrobotConfig)| {
        let mut config = AcrobotConfig::default();
        edit(&mut config);
        match Acrobot::new(config) {
            Err(Error::InvalidParameter { name, .. }) => name,
            other => panic!("expected an invalid parameter, got {other:?}"),
        }
    };
    assert_eq!(bad(|c| c.horizon = 0), "horizon");
    assert_eq!(bad(|c| c.substeps = 0), "substeps");
    assert_eq!(bad(|c| c.substep_time = -0.01), "substep_time");
    assert_eq!(bad(|c| c.link_mass_2 = 0.0), "link_mass_2");
    assert_eq!(bad(|c| c.link_length_1 = f64::NAN), "link_length_1");
    assert_eq!(bad(|c| c.link_com_2 = -0.5), "link_com_2");
    assert_eq!(bad(|c| c.link_inertia_1 = -1.0), "link_inertia_1");
    assert_eq!(bad(|c| c.gravity = f64::NAN), "gravity");
    assert_eq!(bad(|c| c.max_torque = f64::INFINITY), "max_torque");
    assert_eq!(bad(|c| c.initial_angle_std = -0.1), "initial_angle_std");
    assert_eq!(bad(|c| c.discount = 2.0), "discount");
    assert!(Acrobot::new(AcrobotConfig::default()).is_ok());
}

/// A constant full torque (a = 1, τ = 50) for the whole horizon from 20 initial states:
/// without the speed limit the explicit integration diverges to a non-finite state for some of
/// them; with the default limit of 50π rad/s (Box2D's in rllab) every absolute angular speed
/// stays within it and every state stays finite.
#[test]
fn the_speed_limit_keeps_full_torque_roll_outs_finite() {
    let limit = AcrobotConfig::default().max_angular_speed;
    assert_eq!(limit, 50.0 * PI);
    let unlimited = Acrobot::new(AcrobotConfig {
        max_angular_speed: f64::INFINITY,
        ..AcrobotConfig::default()
    })
    .unwrap();
    let acrobot = Acrobot::default();
    let mut n_diverged = 0;
    for i in 0..20 {
        let start = acrobot.reset(&mut rng_for(5, &[i]));
        let mut rng = rng_for(0, &[0]);
        let mut state = start;
        for _ in 0..50 {
            unlimited.step(&mut state, &[1.0], &mut rng).unwrap();
        }
        n_diverged += usize::from(!state.iter().all(|v| v.is_finite()));

        let mut state = start;
        for _ in 0..50 {
            acrobot.step(&mut state, &[1.0], &mut rng).unwrap();
            let [_, _, dtheta1, dtheta2] = state;
            assert!(state.iter().all(|v| v.is_finite()), "{state:?}");
            let dphi2 = dtheta1 + dtheta2;
            // φ̇2 is recomputed as (capped φ̇2 − φ̇1) + φ̇1: within a rounding of the limit.
            assert!(dtheta1.abs() <= limit && dphi2.abs() <= limit * (1.0 + 1e-12));
        }
    }
    assert!(n_diverged > 0, "some unlimited roll-outs diverge");
    let bad = AcrobotConfig {
        max_angular_speed: f64::NAN,
        ..AcrobotConfig::default()
    };
    assert!(matches!(
        Acrobot::new(bad),
        Err(Error::InvalidParameter {
            name: "max_angular_speed",
            ..
        })
    ));
}
