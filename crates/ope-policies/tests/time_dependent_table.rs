//! The time-dependent table against hand computations and its stationary counterpart.

use ope_core::seeding::rng_for;
use ope_core::{DifferentiablePolicy, Policy, Timed};
use ope_policies::{Error, SoftmaxTable, TimeDependentTable, checkpoint};

fn two_step_table() -> TimeDependentTable {
    // Step 0: state 0 → (0.2, 0.8), state 1 → (0.5, 0.5); step 1 on: (0.9, 0.1), (0.3, 0.7).
    TimeDependentTable::from_probabilities(2, 2, 2, &[0.2, 0.8, 0.5, 0.5, 0.9, 0.1, 0.3, 0.7])
        .unwrap()
}

#[test]
fn each_step_uses_its_table_and_later_steps_the_last() {
    let table = two_step_table();
    let mut ws = table.workspace();
    for (step, state, action, p) in [
        (0, 0, 1, 0.8),
        (0, 1, 0, 0.5),
        (1, 0, 0, 0.9),
        (1, 1, 1, 0.7),
        (57, 0, 1, 0.1),
        (57, 1, 0, 0.3),
    ] {
        let log_p = table.log_prob(&Timed::new(step, state), &action, &mut ws);
        assert!(
            (log_p - f64::ln(p)).abs() < 1e-14,
            "{step} {state} {action}"
        );
        assert!((table.probabilities(step, state)[action] - p).abs() < 1e-15);
    }
    // Out of range: never taken.
    assert_eq!(
        table.log_prob(&Timed::new(0, 2), &0, &mut ws),
        f64::NEG_INFINITY
    );
    assert_eq!(
        table.log_prob(&Timed::new(0, 0), &2, &mut ws),
        f64::NEG_INFINITY
    );
}

#[test]
fn a_zero_probability_is_exactly_zero_and_never_sampled() {
    let table = TimeDependentTable::from_probabilities(1, 1, 3, &[0.0, 0.25, 0.75]).unwrap();
    assert_eq!(table.probabilities(0, 0)[0], 0.0);
    let mut ws = table.workspace();
    let mut rng = rng_for(1, &[]);
    let mut counts = [0usize; 3];
    for _ in 0..4000 {
        let (action, log_p) = table.sample(&Timed::new(3, 0), &mut rng, &mut ws);
        assert_eq!(log_p, table.log_prob(&Timed::new(3, 0), &action, &mut ws));
        counts[action] += 1;
    }
    assert_eq!(counts[0], 0);
    // Binomial(4000, 0.25): mean 1000, sd 27.4; ±6 sd never fails for this fixed seed's draws.
    assert!((counts[1] as f64 - 1000.0).abs() < 165.0, "{counts:?}");
}

#[test]
fn the_stationary_table_gives_the_softmax_tables_numbers_at_every_step() {
    let softmax = SoftmaxTable::new(2, 3, 0.7, vec![0.1, -0.4, 1.2, 0.0, 0.3, -2.0]).unwrap();
    for table in [
        TimeDependentTable::stationary(&softmax),
        TimeDependentTable::repeated(&softmax, 4).unwrap(),
    ] {
        let mut ws = table.workspace();
        for step in [0, 1, 3, 10] {
            for s in 0..2 {
                for a in 0..3 {
                    assert_eq!(
                        table.log_prob(&Timed::new(step, s), &a, &mut ws),
                        softmax.log_prob(&s, &a, &mut ())
                    );
                }
            }
        }
        // Sampling draws the same action from the same generator.
        let (mut r1, mut r2) = (rng_for(5, &[]), rng_for(5, &[]));
        for step in 0..20 {
            let s = step % 2;
            assert_eq!(
                table.sample(&Timed::new(step, s), &mut r1, &mut ws),
                softmax.sample(&s, &mut r2, &mut ())
            );
        }
    }
}

#[test]
fn the_gradient_matches_finite_differences() {
    let table = two_step_table();
    let observations = [Timed::new(0, 0), Timed::new(1, 1), Timed::new(9, 0)];
    let actions = [1usize, 0, 1];
    let weights = [0.7, -1.3, 2.0];
    let mut ws = table.workspace();
    let mut grad = vec![0.0; table.n_parameters()];
    table.add_weighted_grad_log_probs(&observations, &actions, &weights, &mut grad, &mut ws);
    let objective = |t: &TimeDependentTable| -> f64 {
        let mut ws = t.workspace();
        observations
            .iter()
            .zip(&actions)
            .zip(&weights)
            .map(|((o, a), w)| w * t.log_prob(o, a, &mut ws))
            .sum()
    };
    let h = 1e-6;
    for i in 0..table.n_parameters() {
        let (mut plus, mut minus) = (table.clone(), table.clone());
        let mut theta = table.parameters().to_vec();
        theta[i] += h;
        plus.set_parameters(&theta).unwrap();
        theta[i] -= 2.0 * h;
        minus.set_parameters(&theta).unwrap();
        let numeric = (objective(&plus) - objective(&minus)) / (2.0 * h);
        assert!(
            (numeric - grad[i]).abs() < 1e-7,
            "θ[{i}]: {numeric} vs {}",
            grad[i]
        );
    }
}

#[test]
fn kl_and_the_largest_log_ratio_compare_step_by_step() {
    let evaluation =
        TimeDependentTable::from_probabilities(1, 2, 2, &[0.5, 0.5, 0.5, 0.5]).unwrap();
    let behavior = two_step_table();
    let mut ws = evaluation.workspace();
    // KL(πe ‖ μ_1(·|0)) = ½ ln(0.5/0.9) + ½ ln(0.5/0.1).
    let kl = evaluation
        .kl_divergence(&behavior, &Timed::new(4, 0), &mut ws)
        .unwrap();
    let expected = 0.5 * (0.5f64 / 0.9).ln() + 0.5 * (0.5f64 / 0.1).ln();
    assert!((kl - expected).abs() < 1e-14);
    // max over (t, s, a) of ln πe − ln μ_t: ln(0.5/0.1) at step 1, state 0, action 1.
    let max = evaluation.max_log_ratio(&behavior).unwrap();
    assert!((max - 5f64.ln()).abs() < 1e-14, "{max}");
    assert!(!evaluation.same_distribution(&behavior));
    assert!(behavior.same_distribution(&behavior.clone()));
}

#[test]
fn files_and_checkpoints_round_trip_to_the_bit_and_bad_files_are_refused() {
    let table = two_step_table();
    assert_eq!(
        TimeDependentTable::from_json(&table.to_json()).unwrap(),
        table
    );
    let bytes = checkpoint::to_bytes(&table).unwrap();
    assert_eq!(
        checkpoint::from_bytes::<TimeDependentTable>(&bytes).unwrap(),
        table
    );
    let json = table.to_json();
    let wrong_kind = json.replace("time-dependent-table", "softmax-table");
    assert!(matches!(
        TimeDependentTable::from_json(&wrong_kind),
        Err(Error::WrongKind { .. })
    ));
    let short = json.replacen("\"n_steps\": 2", "\"n_steps\": 3", 1);
    let message = TimeDependentTable::from_json(&short)
        .unwrap_err()
        .to_string();
    assert!(
        message.contains("n_steps is 3 but theta has 2 layers"),
        "{message}"
    );
    let message = TimeDependentTable::from_probabilities(1, 1, 2, &[0.5, 0.6])
        .unwrap_err()
        .to_string();
    assert!(message.contains("step 0, state 0 sum to"), "{message}");
    let message = TimeDependentTable::from_probabilities(1, 2, 2, &[0.5, 0.5, 1.5, -0.5])
        .unwrap_err()
        .to_string();
    assert!(message.contains("step 0, state 1, action 0"), "{message}");
}
