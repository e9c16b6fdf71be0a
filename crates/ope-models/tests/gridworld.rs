//! The models on the stochastic 10x10 gridworld: the maximum-likelihood model converges to the
//! true MDP (a Hoeffding bound on every transition probability, exact rewards) and its start
//! value to the exact one; DR with the exact model has lower variance than PDIS (exactly
//! on-policy, by a fixed-seed estimate off-policy); DR with the zero model is PDIS; and
//! incremental fitting equals fitting from scratch.

mod common;

use common::{TablePolicy, trajectories};
use ope_core::stats::{self, Summary};
use ope_core::{Estimator, OffPolicyData, Trajectory, ValueModel};
use ope_envs::{Gridworld, TabularMdp};
use ope_models::{
    ExactModel, LearnedModel, MaximumLikelihoodConfig, MaximumLikelihoodModel, UnvisitedPairs,
    ZeroModel,
};

/// The failure probability allowed for the simultaneous Hoeffding bounds below.
const DELTA: f64 = 1e-6;

/// ε(n) = √(ln(2·M·n(n+1)/δ) / (2n)): with probability at least 1 − δ, every one of the
/// `n_outcomes` = M true outcome probabilities p of every pair is estimated within ε(n) by its
/// frequency after n visits, for all n at once.
///
/// Why: by the strong Markov property the next states drawn on successive visits to a pair
/// are i.i.d. from P(·|s, a) (each step of the MDP takes a fresh uniform draw), so the indicator
/// of one outcome over the first m visits is a sum of m i.i.d. Bernoulli(p). Hoeffding gives
/// P(|p̂_m − p| ≥ ε(m)) ≤ 2 exp(−2mε(m)²) = δ / (M m(m+1)); a union bound over the M outcomes and
/// all m ≥ 1 (Σ 1/(m(m+1)) = 1) gives δ, whatever number of visits the data happens to hold.
fn hoeffding_radius(n: u64, n_outcomes: usize) -> f64 {
    let n = n as f64;
    ((2.0 * n_outcomes as f64 * n * (n + 1.0) / DELTA).ln() / (2.0 * n)).sqrt()
}

fn uniform_model(
    gridworld: &Gridworld,
    unvisited: UnvisitedPairs,
) -> (MaximumLikelihoodModel, TablePolicy) {
    let policy = TablePolicy::uniform(gridworld.n_states(), Gridworld::N_ACTIONS);
    let config = MaximumLikelihoodConfig::for_mdp(gridworld.mdp()).with_unvisited(unvisited);
    let model = MaximumLikelihoodModel::new(config, policy.probabilities().to_vec()).unwrap();
    (model, policy)
}

/// The largest |P̂ − P| over the true outcomes of pairs visited at least `min_visits` times,
/// after checking every visited pair against its Hoeffding radius, every observed outcome's
/// reward against the true one, and that nothing impossible was learned.
fn check_against_truth(model: &MaximumLikelihoodModel, truth: &TabularMdp, min_visits: u64) -> f64 {
    let n_outcomes: usize = (0..truth.n_states())
        .flat_map(|s| (0..truth.n_actions()).map(move |a| (s, a)))
        .map(|(s, a)| truth.outcomes(s, a).len())
        .sum();
    let mut largest: f64 = 0.0;
    for state in 0..truth.n_states() {
        // The model only learns terminal states it has seen, and they are truly terminal.
        if model.is_terminal(state) {
            assert!(truth.is_terminal(state), "state {state}");
        }
        if truth.is_terminal(state) {
            continue;
        }
        for action in 0..truth.n_actions() {
            let n = model.n_visits(state, action);
            if n == 0 {
                continue;
            }
            // Every observed next state is a possible one, with exactly its true reward (the
            // gridworld's rewards are integers and depend on (s, a, s') only).
            for count in model.counts(state, action) {
                let outcome = truth
                    .outcomes(state, action)
                    .iter()
                    .find(|o| o.next_state == count.next_state)
                    .unwrap_or_else(|| panic!("impossible {state},{action} -> {count:?}"));
                assert_eq!(
                    model.reward(state, action, count.next_state),
                    Some(outcome.reward)
                );
            }
            let radius = hoeffding_radius(n, n_outcomes);
            for outcome in truth.outcomes(state, action) {
                let error = (model.probability(state, action, outcome.next_state)
                    - outcome.probability)
                    .abs();
                assert!(
                    error <= radius,
                    "pair ({state}, {action}) after {n} visits: error {error} > {radius}"
                );
                if n >= min_visits {
                    largest = largest.max(error);
                }
            }
        }
    }
    largest
}

#[test]
fn the_maximum_likelihood_model_converges_to_the_true_mdp_and_its_value() {
    let gridworld = Gridworld::stochastic();
    let truth = gridworld.mdp();
    let (mut model, policy) = uniform_model(&gridworld, UnvisitedPairs::Zero);
    let exact = ExactModel::new(truth.clone(), policy.probabilities().to_vec()).unwrap();
    let start = gridworld.state_index(0, 0);
    let horizon = truth.horizon();
    let exact_value = exact.state_value(&start, horizon);
    // Pinned independently in ope-envs' tests (a separate Python script).
    assert!((exact_value - -126.040_821_214_150_23).abs() < 1e-9);
    let n_outcomes: usize = (0..truth.n_states())
        .flat_map(|s| (0..4).map(move |a| (s, a)))
        .map(|(s, a)| truth.outcomes(s, a).len())
        .sum();

    let mut returns = Vec::new();
    let mut previous = 0;
    for n in [100u64, 1_000, 10_000] {
        let batch = trajectories(&gridworld, &policy, 11, previous, n - previous);
        previous = n;
        returns.extend(batch.iter().map(|h| h.discounted_return(1.0)));
        model.add_batch(&batch).unwrap();
        model.refit().unwrap();

        // The largest probability error, over pairs with at least 1,000 visits, is within
        // ε(1000) ≈ 0.13; over pairs with 10,000 visits within ε(10⁴) ≈ 0.045 (probability
        // ≥ 1 − 10⁻⁶ for all of them together; fixed seed). Seen with this seed after 10⁴
        // trajectories: 0.025 and 0.005 (Hoeffding ignores that p(1 − p) ≤ 0.09 here).
        let largest = check_against_truth(&model, truth, 1_000);
        assert!(largest <= hoeffding_radius(1_000, n_outcomes));
        let largest = check_against_truth(&model, truth, 10_000);
        assert!(largest <= hoeffding_radius(10_000, n_outcomes));
        if n == 10_000 {
            // The bounds are not vacuous: every trajectory takes its first action at the start,
            // so each start pair has Binomial(10⁴, 1/4) first visits alone (mean 2,500, sd 43).
            for action in 0..4 {
                assert!(model.n_visits(start, action) >= 1_000);
            }
        }

        // v̂_L(start) is within 5 Monte Carlo standard errors of the same data of the exact
        // value. The model's value is the maximum-likelihood estimate of a smooth function of
        // the transition probabilities, hence asymptotically efficient: its error is at most
        // the MC mean's (another asymptotically normal estimator from the same data) in the
        // limit, and in fact far smaller because the model uses the known πe. Errors seen with
        // this seed: 0.009, 0.28 and 0.13 against bounds of 17, 5.0 and 1.5.
        let bound = 5.0 * stats::std_error(&returns).unwrap();
        let error = (model.state_value(&start, horizon) - exact_value).abs();
        assert!(error < bound, "{n} trajectories: error {error} ≥ {bound}");
        assert_eq!(model.values().value(), model.state_value(&start, horizon));
    }
    // The last bound is tight enough to mean something: 1.5 is 1.2% of |v|.
    assert!(5.0 * stats::std_error(&returns).unwrap() < 2.0);
}

/// The exact variances, on-policy, of MC (= PDIS) and of DR with the exact model.
///
/// - MC: E[G²] by backward induction on second moments,
///   m_k(s) = Σ_a π(a|s) Σ_{s'} P(s'|s,a) (r² + 2γ r v_{k−1}(s') + γ² m_{k−1}(s')), minus v².
/// - DR: with the true v, q the TD errors δ_t = R_t + γ v_{k−1}(S_{t+1}) − q_k(S_t, A_t) have
///   mean 0 given the past and (S_t, A_t), so Var(DR) = Σ_t γ^{2t} E[δ_t²] =
///   Σ_t γ^{2t} Σ_s d_t(s) Σ_a π(a|s) Var(r + γ v_{k−1}(S') | s, a), with d_t the probability
///   of being in non-terminal s at time t (forward propagation).
fn exact_on_policy_variances(mdp: &TabularMdp, policy: &[f64], start: usize) -> (f64, f64) {
    let (n_states, n_actions, horizon, gamma) = (
        mdp.n_states(),
        mdp.n_actions(),
        mdp.horizon(),
        mdp.discount(),
    );
    let values = mdp.evaluate_table(policy).unwrap();
    let mut second = vec![0.0; n_states];
    for k in 1..=horizon {
        let v_previous = values.state_values(k - 1);
        let mut next = vec![0.0; n_states];
        for s in (0..n_states).filter(|&s| !mdp.is_terminal(s)) {
            for a in 0..n_actions {
                for o in mdp.outcomes(s, a) {
                    let r = o.reward;
                    next[s] += policy[s * n_actions + a]
                        * o.probability
                        * (r * r
                            + 2.0 * gamma * r * v_previous[o.next_state]
                            + gamma * gamma * second[o.next_state]);
                }
            }
        }
        second = next;
    }
    let v = values.state_value(&start, horizon);
    let mc = second[start] - v * v;

    let mut occupancy = vec![0.0; n_states];
    occupancy[start] = 1.0;
    let (mut dr, mut factor) = (0.0, 1.0);
    for t in 0..horizon {
        let k = horizon - t;
        let v_next = values.state_values(k - 1);
        let mut next = vec![0.0; n_states];
        for s in (0..n_states).filter(|&s| !mdp.is_terminal(s) && occupancy[s] > 0.0) {
            for a in 0..n_actions {
                let weight = occupancy[s] * policy[s * n_actions + a];
                let q = values.action_value(&s, &a, k);
                let mut variance = 0.0;
                for o in mdp.outcomes(s, a) {
                    let deviation = o.reward + gamma * v_next[o.next_state] - q;
                    variance += o.probability * deviation * deviation;
                    if !mdp.is_terminal(o.next_state) {
                        next[o.next_state] += weight * o.probability;
                    }
                }
                dr += factor * weight * variance;
            }
        }
        occupancy = next;
        factor *= gamma * gamma;
    }
    (mc, dr)
}

/// The sample variance of `values` and the standard error of that sample variance,
/// √((m₄ − s⁴)/n) (the delta method, m₄ the sample fourth central moment).
fn sample_variance(values: &[f64]) -> (f64, f64) {
    let summary = Summary::of(values).unwrap();
    let (mean, variance) = (summary.mean, summary.sample_variance.unwrap());
    let n = values.len() as f64;
    let m4 = values.iter().map(|v| (v - mean).powi(4)).sum::<f64>() / n;
    (variance, ((m4 - variance * variance) / n).sqrt())
}

fn dr_and_pdis_values(
    trajectories: &[Trajectory<usize, usize>],
    evaluation: &TablePolicy,
    model: &dyn ValueModel<usize, usize>,
) -> (Vec<f64>, Vec<f64>) {
    let mut with_model = OffPolicyData::new(1.0).unwrap();
    let mut without = OffPolicyData::new(1.0).unwrap();
    for h in trajectories {
        with_model
            .push_logged_with_model(h, evaluation, model, 100, &mut ())
            .unwrap();
        without.push_logged(h, evaluation, &mut ()).unwrap();
    }
    (
        Estimator::Dr.per_trajectory_values(&with_model).unwrap(),
        Estimator::Pdis.per_trajectory_values(&without).unwrap(),
    )
}

#[test]
fn with_the_exact_model_dr_has_lower_variance_than_pdis() {
    let gridworld = Gridworld::stochastic();
    let start = gridworld.state_index(0, 0);
    let evaluation = TablePolicy::uniform(gridworld.n_states(), 4);
    let exact =
        ExactModel::new(gridworld.mdp().clone(), evaluation.probabilities().to_vec()).unwrap();

    // On-policy, exactly: PDIS is MC there, and DR keeps only the transition noise
    // (Var DR ≈ 187.8 against Var MC ≈ 882.9).
    let (mc, dr) = exact_on_policy_variances(gridworld.mdp(), evaluation.probabilities(), start);
    assert!(dr < 0.5 * mc, "exact variances: DR {dr}, MC {mc}");
    // The same from 2,000 fixed-seed trajectories, each sample variance within 5 of its
    // standard errors of the exact one: DR's values come from ExactModel through ope-core, so
    // this checks the model's v̂, q̂ (wrong ones would add variance).
    let on_policy = trajectories(&gridworld, &evaluation, 21, 0, 2_000);
    let (dr_values, pdis_values) = dr_and_pdis_values(&on_policy, &evaluation, &exact);
    for (values, exact_variance) in [(&dr_values, dr), (&pdis_values, mc)] {
        let (variance, std_error) = sample_variance(values);
        assert!(
            (variance - exact_variance).abs() < 5.0 * std_error,
            "sample {variance} ± {std_error}, exact {exact_variance}"
        );
    }

    // Off-policy (behavior favouring north and east, πb = 0.285 or 0.215 per action), by a
    // fixed-seed estimate: DR's sample variance is below half of PDIS's. With this seed the
    // ratio is about 0.04 (851 against 20,300), so the factor-2 margin leaves 12× to spare.
    let behavior = common::softmax(gridworld.n_states(), &[0.3, 0.0, 0.0, 0.3]);
    let off_policy = trajectories(&gridworld, &behavior, 22, 0, 2_000);
    let (dr_values, pdis_values) = dr_and_pdis_values(&off_policy, &evaluation, &exact);
    let (dr_variance, _) = sample_variance(&dr_values);
    let (pdis_variance, _) = sample_variance(&pdis_values);
    assert!(
        dr_variance < 0.5 * pdis_variance,
        "DR {dr_variance}, PDIS {pdis_variance}"
    );
}

#[test]
fn dr_with_the_zero_model_is_pdis() {
    let gridworld = Gridworld::stochastic();
    let evaluation = TablePolicy::uniform(gridworld.n_states(), 4);
    let behavior = common::softmax(gridworld.n_states(), &[0.3, 0.0, 0.0, 0.3]);
    let data = trajectories(&gridworld, &behavior, 31, 0, 500);
    let zero = ZeroModel;
    let (dr_values, pdis_values) = dr_and_pdis_values(
        &data,
        &evaluation,
        LearnedModel::<usize, usize>::value_model(&zero),
    );
    // δ_t = R_t − 0 + γ·0 = R_t and v̂(S_0) = 0 are exact in floating point, so DR adds the same
    // terms as PDIS in the same order: equal to the last bit, not only to rounding.
    assert_eq!(dr_values, pdis_values);
    assert!(dr_values.iter().any(|&v| v != dr_values[0]));
}

#[test]
fn incremental_updates_equal_a_fit_from_scratch() {
    let gridworld = Gridworld::stochastic();
    let behavior = common::softmax(gridworld.n_states(), &[0.3, 0.0, 0.0, 0.3]);
    let data = trajectories(&gridworld, &behavior, 41, 0, 300);
    for unvisited in [
        UnvisitedPairs::Zero,
        UnvisitedPairs::SelfLoop,
        UnvisitedPairs::UniformPrior {
            pseudo_count: 1.5,
            reward: -1.0,
        },
    ] {
        let (mut incremental, _) = uniform_model(&gridworld, unvisited);
        let (mut from_scratch, _) = uniform_model(&gridworld, unvisited);
        let (mut one_by_one, _) = uniform_model(&gridworld, unvisited);
        let mut first = 0;
        for size in [1, 50, 0, 149, 100] {
            incremental.add_batch(&data[first..first + size]).unwrap();
            incremental.refit().unwrap();
            first += size;
        }
        assert_eq!(first, data.len());
        from_scratch.add_batch(&data).unwrap();
        from_scratch.refit().unwrap();
        for h in &data {
            LearnedModel::observe(&mut one_by_one, h).unwrap();
        }
        one_by_one.refit().unwrap();
        // Counts, fitted MDP and values, exactly (rewards are summed in the same order).
        assert_eq!(incremental, from_scratch, "{unvisited:?}");
        assert_eq!(one_by_one, from_scratch, "{unvisited:?}");
        assert_eq!(
            serde_json::to_string(&incremental).unwrap(),
            serde_json::to_string(&from_scratch).unwrap()
        );
        let n_steps: usize = data.iter().map(Trajectory::len).sum();
        assert_eq!(from_scratch.n_transitions(), n_steps as u64);
        assert_eq!(from_scratch.n_trajectories(), 300);
    }
}

#[test]
fn the_fitted_values_satisfy_the_identity_dr_needs() {
    // v̂_k(s) = Σ_a πe(a|s) q̂_k(s, a) at every state and k, for every treatment.
    let gridworld = Gridworld::stochastic();
    let evaluation = common::softmax(gridworld.n_states(), &[0.4, -0.1, 0.0, 0.2]);
    let data = trajectories(&gridworld, &evaluation, 51, 0, 30);
    for unvisited in [
        UnvisitedPairs::Zero,
        UnvisitedPairs::SelfLoop,
        UnvisitedPairs::UniformPrior {
            pseudo_count: 4.0,
            reward: 0.5,
        },
    ] {
        let config = MaximumLikelihoodConfig::for_mdp(gridworld.mdp()).with_unvisited(unvisited);
        let mut model = MaximumLikelihoodModel::with_policy(config, &evaluation).unwrap();
        model.add_batch(&data).unwrap();
        model.refit().unwrap();
        for k in 0..=100 {
            for s in 0..gridworld.n_states() {
                let expected: f64 = (0..4)
                    .map(|a| evaluation.probabilities()[s * 4 + a] * model.action_value(&s, &a, k))
                    .sum();
                let v = model.state_value(&s, k);
                assert!(
                    (v - expected).abs() <= 1e-12 * (1.0 + v.abs()),
                    "{unvisited:?}"
                );
            }
        }
    }
}
