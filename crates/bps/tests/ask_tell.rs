//! Ask/tell (`bps::ask_tell`): a batch told is the in-process iteration to the bit, on a
//! softmax table (trajectory by trajectory) and a Gaussian MLP (lock-step); and every refusal
//! names what is wrong and leaves the search unchanged.

use std::sync::Arc;

use bps::ask_tell::{AskTell, ModelFactory, STATE_VERSION, SearchMethod};
use bps::{BpgConfig, BpgEstimator, Error, Executor, OnPolicy, Problem, RunReport};
use ope_core::intervals::IntervalMethod;
use ope_core::seeding::rng_for;
use ope_core::{DifferentiablePolicy, Environment, Trajectory, rollout};
use ope_envs::{CartPoleSwingUp, Gridworld};
use ope_models::{
    MaximumLikelihoodConfig, MaximumLikelihoodModel, RidgeActionValueModel, ValueRegressionConfig,
};
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};
use serde::Serialize;
use serde::de::DeserializeOwned;

/// A client's loop: each batch rolled out by the caller with the generator an in-process run
/// gives each trajectory ([`AskTell::trajectory_rng`]).
fn client_batch<E, P>(
    search: &AskTell<E, P>,
    environment: &E,
) -> Vec<Trajectory<E::Observation, E::Action>>
where
    E: Environment + 'static,
    E::Observation: ope_data::Loggable + 'static,
    E::Action: ope_data::Loggable + 'static,
    P: DifferentiablePolicy<E::Observation, E::Action> + Clone + 'static,
{
    let behavior = search.behavior();
    let mut workspace = behavior.workspace();
    (0..search.batch_size())
        .map(|j| {
            rollout(
                environment,
                behavior,
                &mut search.trajectory_rng(j),
                &mut workspace,
            )
            .unwrap()
        })
        .collect()
}

/// The report's every number, bit for bit (serde_json writes shortest round-trip decimals).
fn bits(report: &RunReport) -> String {
    let mut report = report.clone();
    report.termination = bps::Termination::MaxIterations;
    serde_json::to_string(&report).unwrap()
}

fn assert_same_as_in_process<E, P>(
    environment: E,
    evaluation: P,
    method: SearchMethod,
    batch: usize,
    iterations: usize,
) where
    E: Environment + Clone + 'static,
    E::Observation: ope_data::Loggable + Serialize + DeserializeOwned + 'static,
    E::Action: ope_data::Loggable + Serialize + DeserializeOwned + 'static,
    P: DifferentiablePolicy<E::Observation, E::Action>
        + Clone
        + Serialize
        + DeserializeOwned
        + 'static,
{
    assert_same_with_model(environment, evaluation, method, batch, iterations, None);
}

/// [`assert_same_as_in_process`] with DR's model from `model`, when given.
fn assert_same_with_model<E, P>(
    environment: E,
    evaluation: P,
    method: SearchMethod,
    batch: usize,
    iterations: usize,
    model: Option<ModelFactory<E::Observation, E::Action, P>>,
) where
    E: Environment + Clone + 'static,
    E::Observation: ope_data::Loggable + Serialize + DeserializeOwned + 'static,
    E::Action: ope_data::Loggable + Serialize + DeserializeOwned + 'static,
    P: DifferentiablePolicy<E::Observation, E::Action>
        + Clone
        + Serialize
        + DeserializeOwned
        + 'static,
{
    let seed = 11;
    let problem = Problem {
        environment: &environment,
        evaluation_policy: &evaluation,
        batch_size: batch,
        seed,
    };
    let fresh = || model.as_ref().expect("a DR method has a model")(&evaluation).unwrap();
    let in_process = match method {
        SearchMethod::Mc => {
            Executor::new(problem, OnPolicy::monte_carlo(&evaluation), iterations).run()
        }
        SearchMethod::Dr => Executor::new(
            problem,
            OnPolicy::doubly_robust(&evaluation, fresh()),
            iterations,
        )
        .run(),
        SearchMethod::Bpg(config) if config.estimator == BpgEstimator::Dr => Executor::new(
            problem,
            bps::Bpg::with_model(&evaluation, config, fresh()).unwrap(),
            iterations,
        )
        .run(),
        SearchMethod::Bpg(config) => Executor::new(
            problem,
            bps::Bpg::new(&evaluation, config).unwrap(),
            iterations,
        )
        .run(),
    }
    .unwrap();
    let start = |environment: E| match &model {
        Some(model) => AskTell::new_with_model(
            environment,
            evaluation.clone(),
            method,
            batch,
            seed,
            model.clone(),
        ),
        None => AskTell::new(environment, evaluation.clone(), method, batch, seed),
    };
    let mut search = start(environment.clone()).unwrap();
    for _ in 0..iterations {
        let trajectories = client_batch(&search, &environment);
        search.tell(trajectories).unwrap();
    }
    let told = search.report().unwrap();
    assert_eq!(bits(&told), bits(&in_process), "{}", method.name());
    if model.is_some() {
        // The model was fitted and used: every batch after the first has its held-out R².
        assert!(
            told.records[1..]
                .iter()
                .all(|r| r.model_r_squared.is_some()),
            "{}",
            method.name()
        );
    }
    // The behavior handed out after the last batch is the one the run ended with.
    let ended: Vec<u64> = in_process
        .behavior_parameters
        .iter()
        .map(|x| x.to_bits())
        .collect();
    let handed: Vec<u64> = search
        .behavior()
        .parameters()
        .iter()
        .map(|x| x.to_bits())
        .collect();
    assert_eq!(handed, ended);
    if let SearchMethod::Bpg(_) = method {
        // It moved: the comparison is not of two unchanged policies.
        assert_ne!(search.behavior().parameters(), evaluation.parameters());
    }
    // Saved and loaded, the search is the same to the bit, and goes on the same.
    let mut file = Vec::new();
    search.save(&mut file).unwrap();
    let mut loaded = match &model {
        Some(model) => {
            AskTell::<E, P>::load_with_model(&file[..], environment.clone(), model.clone())
        }
        None => AskTell::<E, P>::load(&file[..], environment.clone()),
    }
    .unwrap();
    assert_eq!(bits(&loaded.report().unwrap()), bits(&told));
    let next = client_batch(&search, &environment);
    let a = search.tell(next.clone()).unwrap().clone();
    let b = loaded.tell(next).unwrap().clone();
    assert_eq!(
        serde_json::to_string(&a).unwrap(),
        serde_json::to_string(&b).unwrap()
    );
}

/// DR's model on the 4x4 gridworld, as `bps bpg` fits it: the maximum-likelihood model of the
/// MDP's shape.
fn gridworld_model() -> ModelFactory<usize, usize, SoftmaxTable> {
    let config = MaximumLikelihoodConfig::for_mdp(Gridworld::deterministic().mdp());
    Arc::new(move |policy| {
        Ok(Box::new(MaximumLikelihoodModel::with_policy(
            config, policy,
        )?))
    })
}

/// A Monte Carlo search for the uniform policy's value on the 4x4 gridworld.
fn gridworld_mc(batch: usize, seed: u64) -> AskTell<Gridworld, SoftmaxTable> {
    let evaluation = SoftmaxTable::uniform(16, 4).unwrap();
    AskTell::new(
        Gridworld::deterministic(),
        evaluation,
        SearchMethod::Mc,
        batch,
        seed,
    )
    .unwrap()
}

fn bpg(estimator: BpgEstimator) -> SearchMethod {
    SearchMethod::Bpg(BpgConfig {
        estimator,
        ..BpgConfig::default()
    })
}

#[test]
fn a_told_softmax_table_batch_is_the_in_process_iteration_to_the_bit() {
    let evaluation = SoftmaxTable::uniform(16, 4).unwrap();
    for method in [
        SearchMethod::Mc,
        bpg(BpgEstimator::Is),
        bpg(BpgEstimator::Pdis),
    ] {
        assert_same_as_in_process(
            Gridworld::deterministic(),
            evaluation.clone(),
            method,
            30,
            6,
        );
    }
    // Plain gradient descent too, whose step is the gradient itself.
    let sgd = SearchMethod::Bpg(BpgConfig {
        update: bps::UpdateConfig::Sgd(bps::SgdConfig {
            step_size: 1e-4,
            ..Default::default()
        }),
        ..BpgConfig::default()
    });
    assert_same_as_in_process(Gridworld::deterministic(), evaluation, sgd, 30, 4);
}

#[test]
fn a_told_gaussian_mlp_batch_is_the_in_process_lock_step_iteration_to_the_bit() {
    let config = MlpConfig::new(4, 1).with_hidden_sizes(vec![8]);
    let evaluation = GaussianMlp::new(config, &mut rng_for(5, &[0])).unwrap();
    // Swing-up episodes end at different times (the cart leaves the track), so the lock-step
    // order of rows is not the trajectory order.
    let cartpole = CartPoleSwingUp::default();
    for method in [
        SearchMethod::Mc,
        bpg(BpgEstimator::Is),
        bpg(BpgEstimator::Pdis),
    ] {
        assert_same_as_in_process(cartpole.clone(), evaluation.clone(), method, 24, 3);
    }
}

#[test]
fn told_dr_batches_are_the_in_process_iterations_to_the_bit() {
    // The model is refitted after every batch told, and again from the batches on load.
    let gridworld = Gridworld::deterministic();
    let tabular = gridworld_model();
    let evaluation = SoftmaxTable::uniform(16, 4).unwrap();
    for method in [SearchMethod::Dr, bpg(BpgEstimator::Dr)] {
        assert_same_with_model(
            gridworld.clone(),
            evaluation.clone(),
            method,
            20,
            4,
            Some(tabular.clone()),
        );
    }
    // Cart-pole in lock-step, with the ridge action-value model.
    let mlp = GaussianMlp::new(
        MlpConfig::new(4, 1).with_hidden_sizes(vec![8]),
        &mut rng_for(5, &[0]),
    )
    .unwrap();
    let ridge: ModelFactory<[f64; 4], [f64; 1], GaussianMlp> = Arc::new(|policy| {
        let config = ValueRegressionConfig::new(4, 50, 1.0).with_ridge(1e-3);
        Ok(Box::new(RidgeActionValueModel::new(
            config,
            policy.clone(),
        )?))
    });
    assert_same_with_model(
        CartPoleSwingUp::default(),
        mlp,
        bpg(BpgEstimator::Dr),
        24,
        3,
        Some(ridge),
    );
}

#[test]
fn a_batch_dr_s_model_refuses_leaves_the_search_and_its_model_as_they_were() {
    // The maximum-likelihood model needs each trajectory's final state; a batch without one
    // passes every check before the iteration and fails in the model's refit, after the method
    // has begun. The search is then rebuilt from its batches with a fresh model: it reports
    // and goes on exactly as a search never told the bad batch.
    let gridworld = Gridworld::deterministic();
    let model = gridworld_model();
    let evaluation = SoftmaxTable::uniform(16, 4).unwrap();
    let start = || {
        AskTell::new_with_model(
            Gridworld::deterministic(),
            evaluation.clone(),
            bpg(BpgEstimator::Dr),
            10,
            2,
            model.clone(),
        )
        .unwrap()
    };
    let (mut search, mut clean) = (start(), start());
    for _ in 0..2 {
        let batch = client_batch(&search, &gridworld);
        search.tell(batch.clone()).unwrap();
        clean.tell(batch).unwrap();
    }
    let before = bits(&search.report().unwrap());
    let good = client_batch(&search, &gridworld);
    let mut bad = good.clone();
    bad[3].final_observation = None;
    let message = search.tell(bad).unwrap_err().to_string();
    assert!(message.contains("final observation"), "{message}");
    assert_eq!(bits(&search.report().unwrap()), before);
    assert_eq!(search.n_batches(), 2);
    let a = search.tell(good.clone()).unwrap().clone();
    let b = clean.tell(good).unwrap().clone();
    assert_eq!(
        serde_json::to_string(&a).unwrap(),
        serde_json::to_string(&b).unwrap()
    );
    assert!(a.model_r_squared.is_some());
}

/// A BPG search on the gridworld after two batches, and the third batch its client ran.
fn gridworld_search() -> (
    AskTell<Gridworld, SoftmaxTable>,
    Vec<Trajectory<usize, usize>>,
) {
    let evaluation = SoftmaxTable::uniform(16, 4).unwrap();
    let mut search = AskTell::new(
        Gridworld::deterministic(),
        evaluation,
        bpg(BpgEstimator::Is),
        10,
        3,
    )
    .unwrap();
    for _ in 0..2 {
        let batch = client_batch(&search, &Gridworld::deterministic());
        search.tell(batch).unwrap();
    }
    let batch = client_batch(&search, &Gridworld::deterministic());
    (search, batch)
}

fn saved<E, P>(search: &AskTell<E, P>) -> Vec<u8>
where
    E: Environment + 'static,
    E::Observation: ope_data::Loggable + Serialize + DeserializeOwned + 'static,
    E::Action: ope_data::Loggable + Serialize + DeserializeOwned + 'static,
    P: DifferentiablePolicy<E::Observation, E::Action>
        + Clone
        + Serialize
        + DeserializeOwned
        + 'static,
{
    let mut file = Vec::new();
    search.save(&mut file).unwrap();
    file
}

/// `tell(batch)` fails with an error whose message contains every one of `words`, and the
/// search is as it was.
fn refused(
    search: &mut AskTell<Gridworld, SoftmaxTable>,
    batch: Vec<Trajectory<usize, usize>>,
    words: &[&str],
) -> Error {
    let before = saved(search);
    let report = bits(&search.report().unwrap());
    let error = search.tell(batch).unwrap_err();
    let message = error.to_string();
    for word in words {
        assert!(message.contains(word), "{word:?} not in {message:?}");
    }
    assert_eq!(saved(search), before, "the state changed after: {message}");
    assert_eq!(bits(&search.report().unwrap()), report, "{message}");
    error
}

#[test]
fn data_from_another_behavior_is_refused_naming_the_trajectory_and_step() {
    let (mut search, batch) = gridworld_search();
    // One step logged 1e-6 away from the behavior's log-probability: another policy's data.
    let mut changed = batch.clone();
    changed[7].steps[2].behavior_log_prob += 1e-6;
    let error = refused(
        &mut search,
        changed,
        &["trajectory 7, step 2", "another policy"],
    );
    assert!(matches!(
        error,
        Error::BehaviorMismatch {
            trajectory: 7,
            step: 2,
            ..
        }
    ));
    // Within the documented tolerance (1e-9 relative, absolute below 1) it is the same policy.
    let mut rounded = batch.clone();
    let lp = rounded[7].steps[2].behavior_log_prob;
    rounded[7].steps[2].behavior_log_prob = lp + 0.5e-9 * lp.abs().max(1.0);
    search.tell(rounded).unwrap();
    // The previous behavior's batch, told after the behavior moved, is refused too.
    let stale = client_batch_of(&search, 0);
    refused(&mut search, stale, &["trajectory 0", "another policy"]);
    // A mismatch is found inside the method's iteration, so the search was rebuilt from its
    // batches: it goes on as one that never saw the refused batches.
    let (mut untouched, _) = gridworld_search();
    untouched.tell(search.batches()[2].clone()).unwrap();
    let next = client_batch(&search, &Gridworld::deterministic());
    let a = serde_json::to_string(search.tell(next.clone()).unwrap()).unwrap();
    let b = serde_json::to_string(untouched.tell(next).unwrap()).unwrap();
    assert_eq!(a, b);
}

/// A batch run with πe (the first behavior of BPG) rather than the current behavior.
fn client_batch_of(
    search: &AskTell<Gridworld, SoftmaxTable>,
    offset: u64,
) -> Vec<Trajectory<usize, usize>> {
    let policy = search.evaluation_policy();
    (0..search.batch_size())
        .map(|j| {
            rollout(
                &Gridworld::deterministic(),
                policy,
                &mut rng_for(77 + offset, &[j as u64]),
                &mut (),
            )
            .unwrap()
        })
        .collect()
}

#[test]
fn a_batch_told_twice_is_refused() {
    // Monte Carlo's behavior never changes, so only the repeat itself can be caught.
    let mut search = gridworld_mc(10, 3);
    let batch = client_batch(&search, &Gridworld::deterministic());
    search.tell(batch.clone()).unwrap();
    let before = saved(&search);
    let message = search.tell(batch).unwrap_err().to_string();
    assert!(message.contains("batch 0 again"), "{message}");
    assert_eq!(saved(&search), before);
}

#[test]
fn bad_batches_are_refused_and_leave_the_search_unchanged() {
    let (mut search, batch) = gridworld_search();
    refused(&mut search, Vec::new(), &["no trajectories"]);
    refused(
        &mut search,
        batch[..9].to_vec(),
        &["9 trajectories", "exactly the batch size, 10"],
    );
    let mut reward = batch.clone();
    reward[4].steps[0].reward = f64::NAN;
    refused(
        &mut search,
        reward,
        &["trajectory 4, step 0", "reward NaN is not finite"],
    );
    let mut action = batch.clone();
    action[2].steps[1].action = 4;
    refused(
        &mut search,
        action,
        &["trajectory 2, step 1", "action 4 is outside 0..4"],
    );
    let mut state = batch.clone();
    state[3].steps[0].observation = 16;
    refused(
        &mut search,
        state,
        &["trajectory 3, step 0", "state 16 is outside 0..16"],
    );
    let mut long = batch.clone();
    let horizon = Gridworld::deterministic().horizon();
    let step = long[0].steps[0].clone();
    long[0].steps = vec![step; horizon + 1];
    refused(
        &mut search,
        long,
        &["trajectory 0", "more than the horizon"],
    );
    // And the good batch still goes in, as the third, exactly as into a search that never saw
    // the refused ones: a refusal changed nothing inside the method either.
    let (mut untouched, same) = gridworld_search();
    assert_eq!(same, batch);
    let expected = serde_json::to_string(untouched.tell(same).unwrap()).unwrap();
    let told = serde_json::to_string(search.tell(batch).unwrap()).unwrap();
    assert_eq!(told, expected);
    assert_eq!(
        bits(&search.report().unwrap()),
        bits(&untouched.report().unwrap())
    );
    assert_eq!(search.n_batches(), 3);
}

#[test]
fn monte_carlo_takes_batches_of_other_sizes() {
    // The running estimate is the mean of every return told: checked by hand here.
    let mut search = gridworld_mc(10, 3);
    let first = client_batch(&search, &Gridworld::deterministic());
    search.tell(first[..4].to_vec()).unwrap();
    let second = client_batch(&search, &Gridworld::deterministic());
    search.tell(second.clone()).unwrap();
    let returns: Vec<f64> = first[..4]
        .iter()
        .chain(&second)
        .map(|h| h.discounted_return(1.0))
        .collect();
    let mean = returns.iter().sum::<f64>() / returns.len() as f64;
    let estimate = search.estimate().unwrap();
    assert_eq!(estimate.n_trajectories, 14);
    assert!((estimate.estimate - mean).abs() <= 1e-12 * mean.abs().max(1.0));
    let message = search.tell(first[..1].to_vec()).unwrap_err().to_string();
    assert!(message.contains("at least 2"), "{message}");
}

#[test]
fn a_small_monte_carlo_batch_is_judged_against_its_own_size() {
    // On-policy every weight is 1, so a batch of 3 has an effective sample size of 3: all of
    // its own size. Judged against k = 100 it would be under the 5% collapse threshold (5).
    let mut search = gridworld_mc(100, 3);
    let batch = client_batch(&search, &Gridworld::deterministic());
    search.tell(batch[..3].to_vec()).unwrap();
    let estimate = search.estimate().unwrap();
    assert_eq!(estimate.records[0].effective_sample_size, 3.0);
    assert!(
        estimate.diagnostics.reliable && estimate.diagnostics.warnings.is_empty(),
        "{:?}",
        estimate.diagnostics.warnings
    );
}

#[test]
fn an_unbounded_bootstrap_interval_gives_way_to_the_t_interval() {
    // Batches of 2: a resample within a batch repeats one value half the time, so far more
    // than 2.5% of the resamples have no spread and the bootstrap's ends are infinite.
    let mut search = gridworld_mc(2, 5);
    for _ in 0..3 {
        let batch = client_batch(&search, &Gridworld::deterministic());
        search.tell(batch).unwrap();
    }
    let report = search.report().unwrap();
    let bootstrap = report
        .confidence_bounds(IntervalMethod::Bootstrap, None)
        .unwrap()
        .interval(0.95)
        .unwrap();
    assert!(
        bootstrap.iter().any(|end| end.is_infinite()),
        "{bootstrap:?}"
    );
    let t = report
        .confidence_bounds(IntervalMethod::T, None)
        .unwrap()
        .interval(0.95)
        .unwrap();
    let estimate = search.estimate().unwrap();
    assert_eq!(estimate.ci_method, IntervalMethod::T);
    assert_eq!(estimate.ci95, t);
    assert!(t[0] < estimate.estimate && estimate.estimate < t[1]);
}

#[test]
fn methods_that_need_a_simulator_or_a_model_are_refused() {
    let evaluation = SoftmaxTable::uniform(16, 4).unwrap();
    let dr = SearchMethod::Bpg(BpgConfig {
        estimator: BpgEstimator::Dr,
        ..BpgConfig::default()
    });
    let message = AskTell::new(Gridworld::deterministic(), evaluation.clone(), dr, 10, 0)
        .err()
        .unwrap()
        .to_string();
    assert!(
        message.contains("dr-bpg needs a learned model") && message.contains("new_with_model"),
        "{message}"
    );
    let small = AskTell::new(
        Gridworld::deterministic(),
        evaluation,
        SearchMethod::Mc,
        1,
        0,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(small.contains("batch_size"), "{small}");
}

#[test]
fn a_corrupt_truncated_or_foreign_state_is_refused() {
    let (search, _) = gridworld_search();
    let file = String::from_utf8(saved(&search)).unwrap();
    let load = |text: &str| {
        AskTell::<Gridworld, SoftmaxTable>::load(text.as_bytes(), Gridworld::deterministic())
    };
    assert!(load(&file).is_ok());
    let truncated = &file[..file.len() / 2];
    assert!(
        load(truncated)
            .err()
            .unwrap()
            .to_string()
            .contains("truncated or corrupt")
    );
    // One digit of a reward changed inside the payload.
    let at = file.find("\\\"reward\\\":").unwrap() + "\\\"reward\\\":".len();
    let mut corrupt = file.clone().into_bytes();
    corrupt[at] = if corrupt[at] == b'-' { b'1' } else { b'-' };
    let message = load(std::str::from_utf8(&corrupt).unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(message.contains("checksum mismatch"), "{message}");
    let other = file.replacen(&format!("\"version\":{STATE_VERSION}"), "\"version\":99", 1);
    let message = load(&other).err().unwrap().to_string();
    assert!(message.contains("format version 99"), "{message}");
    assert!(
        load("{}")
            .err()
            .unwrap()
            .to_string()
            .contains("saved search state")
    );
}
