//! Cart-pole swing-up (SPEC §4; rllab's `CartpoleSwingupEnv` with its equations of motion
//! instead of Box2D).
//!
//! A pole hinged on a cart that moves along a track; the pole starts hanging down and the agent
//! pushes the cart to swing it up and balance it. θ = 0 is upright and θ grows counter-clockwise;
//! the pole's centre of mass is at (x − l sin θ, l cos θ).
//!
//! Equations of motion (Lagrange, with M = cart mass + pole mass and J = I + m l²):
//!
//! θ̈ = [m g l sin θ + m l cos θ (F − m l θ̇² sin θ)/M] / [J − m² l² cos² θ / M],
//! ẍ = (F − m l θ̇² sin θ + m l cos θ θ̈)/M,
//!
//! integrated by one semi-implicit Euler step of h per action: ẋ += h ẍ, θ̇ += h θ̈ (both
//! accelerations taken at the old state), then x += h ẋ, θ += h θ̇ with the new velocities.
//! Their conserved energy (for F = 0) is [`CartPoleSwingUp::mechanical_energy`].

use ope_core::space::Space;
use ope_core::{Environment, Transition};
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

use crate::error::{
    Result, check_discount, check_finite, check_horizon, check_non_negative, check_positive,
    invalid,
};

const CONTEXT: &str = "cart-pole";

/// The constants of cart-pole swing-up; the defaults are SPEC §4's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CartPoleSwingUpConfig {
    /// Cart mass (kg), 1.0.
    pub cart_mass: f64,
    /// Pole mass m (kg), 0.1.
    pub pole_mass: f64,
    /// l, the distance from the pivot to the pole's centre of mass (m), 0.5.
    pub pole_com_distance: f64,
    /// I, the pole's moment of inertia about its centre of mass (kg m²), 0.0084167 (a 0.1 x 1.0
    /// rectangle of mass 0.1).
    pub pole_inertia: f64,
    /// g (m/s²), 10.
    pub gravity: f64,
    /// h, the time step of the one semi-implicit Euler step per action (s), 0.05.
    pub time_step: f64,
    /// The force is F = clip(force_scale · a, −max_force, max_force) for action a; 10.
    pub force_scale: f64,
    /// See `force_scale`; 10 (N).
    pub max_force: f64,
    /// The episode ends when |x| exceeds this after a step (m), 3.
    pub position_limit: f64,
    /// The reward of the step that leaves the track, instead of cos θ; −100.
    pub out_of_bounds_reward: f64,
    /// L, the largest number of actions in an episode, 50.
    pub horizon: usize,
    /// γ, 1.
    pub discount: f64,
    /// Lower corner of the uniform initial-state box [x, ẋ, θ, θ̇]: [−1, −2, π − 1, −3].
    pub initial_low: [f64; 4],
    /// Upper corner of the uniform initial-state box: [1, 2, π + 1, 3].
    pub initial_high: [f64; 4],
}

impl Default for CartPoleSwingUpConfig {
    fn default() -> Self {
        Self {
            cart_mass: 1.0,
            pole_mass: 0.1,
            pole_com_distance: 0.5,
            pole_inertia: 0.0084167,
            gravity: 10.0,
            time_step: 0.05,
            force_scale: 10.0,
            max_force: 10.0,
            position_limit: 3.0,
            out_of_bounds_reward: -100.0,
            horizon: 50,
            discount: 1.0,
            initial_low: [-1.0, -2.0, PI - 1.0, -3.0],
            initial_high: [1.0, 2.0, PI + 1.0, 3.0],
        }
    }
}

impl CartPoleSwingUpConfig {
    /// Checks every constant.
    ///
    /// # Errors
    /// [`crate::Error::InvalidParameter`] naming the field: masses, l, h and the position limit
    /// must be finite and positive, the inertia and the maximum force finite and non-negative,
    /// g, the force scale and the out-of-bounds reward finite, the horizon at least 1, the
    /// discount in \[0, 1\], and the initial box finite with low ≤ high.
    pub fn validate(&self) -> Result<()> {
        check_positive(CONTEXT, "cart_mass", self.cart_mass)?;
        check_positive(CONTEXT, "pole_mass", self.pole_mass)?;
        check_positive(CONTEXT, "pole_com_distance", self.pole_com_distance)?;
        check_non_negative(CONTEXT, "pole_inertia", self.pole_inertia)?;
        check_finite(CONTEXT, "gravity", self.gravity)?;
        check_positive(CONTEXT, "time_step", self.time_step)?;
        check_finite(CONTEXT, "force_scale", self.force_scale)?;
        check_non_negative(CONTEXT, "max_force", self.max_force)?;
        check_positive(CONTEXT, "position_limit", self.position_limit)?;
        check_finite(CONTEXT, "out_of_bounds_reward", self.out_of_bounds_reward)?;
        check_horizon(CONTEXT, self.horizon)?;
        check_discount(CONTEXT, self.discount)?;
        for i in 0..4 {
            check_finite(CONTEXT, "initial_low", self.initial_low[i])?;
            check_finite(CONTEXT, "initial_high", self.initial_high[i])?;
            if self.initial_low[i] > self.initial_high[i] {
                return Err(invalid(
                    CONTEXT,
                    "initial_low",
                    format!(
                        "component {i} is {} but the upper bound is {}",
                        self.initial_low[i], self.initial_high[i]
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Cart-pole swing-up, an [`Environment`] with state = observation = [x, ẋ, θ, θ̇] (θ not
/// wrapped) and action `[a]`, the force command before scaling and clipping.
///
/// - [`reset`](Environment::reset) draws x, ẋ, θ, θ̇ in that order, each `low + (high − low)·u`
///   with one `u = rng.random::<f64>()` in \[0, 1).
/// - [`step`](Environment::step) consumes no random numbers. Its reward is cos θ after the step,
///   or, if |x| > `position_limit` after the step, `out_of_bounds_reward` and the episode ends.
///
/// ```
/// use ope_core::{Environment, seeding::rng_for};
/// use ope_envs::CartPoleSwingUp;
///
/// let cartpole = CartPoleSwingUp::default();
/// let mut rng = rng_for(0, &[0]);
/// let mut state = cartpole.reset(&mut rng);
/// let transition = cartpole.step(&mut state, &[0.5], &mut rng)?;
/// assert_eq!(transition.reward, state[2].cos());
/// assert!(cartpole.step(&mut state, &[f64::NAN], &mut rng).is_err());
/// # Ok::<(), ope_core::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct CartPoleSwingUp {
    config: CartPoleSwingUpConfig,
}

impl Default for CartPoleSwingUp {
    /// SPEC §4's cart-pole swing-up.
    fn default() -> Self {
        Self {
            config: CartPoleSwingUpConfig::default(),
        }
    }
}

impl CartPoleSwingUp {
    /// Cart-pole swing-up with the given constants.
    ///
    /// # Errors
    /// As [`CartPoleSwingUpConfig::validate`].
    pub fn new(config: CartPoleSwingUpConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The constants.
    pub fn config(&self) -> &CartPoleSwingUpConfig {
        &self.config
    }

    /// [g_min, g_max], bounds on the return of any episode: every reward cos θ lies in
    /// [−1, 1] except the one out-of-bounds reward, which ends the episode, so
    /// g ∈ [−Σ_t γ^t + min(0, r_out + 1), Σ_t γ^t + max(0, r_out − 1)] (γ ≤ 1): [−149, 50] with
    /// the defaults. The bounded interval methods (`ope_core::intervals`) need it for Monte
    /// Carlo.
    ///
    /// ```
    /// use ope_envs::{CartPoleSwingUp, CartPoleSwingUpConfig};
    /// let env = CartPoleSwingUp::new(CartPoleSwingUpConfig::default())?;
    /// assert_eq!(env.return_range(), [-149.0, 50.0]);
    /// # Ok::<(), ope_envs::Error>(())
    /// ```
    pub fn return_range(&self) -> [f64; 2] {
        let c = &self.config;
        let steps: f64 = (0..c.horizon).map(|t| c.discount.powi(t as i32)).sum();
        let out = c.out_of_bounds_reward;
        [-steps + (out + 1.0).min(0.0), steps + (out - 1.0).max(0.0)]
    }

    /// The force F = clip(force_scale · a, −max_force, max_force) of action a.
    pub fn force(&self, action: f64) -> f64 {
        (self.config.force_scale * action).clamp(-self.config.max_force, self.config.max_force)
    }

    /// (ẍ, θ̈) at `state` under force `force`.
    fn accelerations(&self, [_, _, theta, theta_dot]: [f64; 4], force: f64) -> (f64, f64) {
        let c = &self.config;
        let (m, l) = (c.pole_mass, c.pole_com_distance);
        let total_mass = c.cart_mass + m;
        let inertia_about_pivot = c.pole_inertia + m * l * l;
        let (sin, cos) = theta.sin_cos();
        let push = force - m * l * theta_dot * theta_dot * sin;
        let theta_acc = (m * c.gravity * l * sin + m * l * cos * push / total_mass)
            / (inertia_about_pivot - m * m * l * l * cos * cos / total_mass);
        let x_acc = (push + m * l * cos * theta_acc) / total_mass;
        (x_acc, theta_acc)
    }

    /// The mechanical energy ½ M ẋ² − m l cos θ ẋ θ̇ + ½ J θ̇² + m g l cos θ, which the
    /// equations of motion conserve when F = 0 (the integrator only approximately).
    pub fn mechanical_energy(&self, state: &[f64; 4]) -> f64 {
        let c = &self.config;
        let [_, x_dot, theta, theta_dot] = *state;
        let (m, l) = (c.pole_mass, c.pole_com_distance);
        let total_mass = c.cart_mass + m;
        let inertia_about_pivot = c.pole_inertia + m * l * l;
        0.5 * total_mass * x_dot * x_dot - m * l * theta.cos() * x_dot * theta_dot
            + 0.5 * inertia_about_pivot * theta_dot * theta_dot
            + m * c.gravity * l * theta.cos()
    }
}

impl Environment for CartPoleSwingUp {
    type Observation = [f64; 4];
    type Action = [f64; 1];
    type State = [f64; 4];

    fn observation_space(&self) -> Option<Space> {
        Some(Space::Continuous(4))
    }

    fn action_space(&self) -> Option<Space> {
        Some(Space::Continuous(1))
    }

    fn horizon(&self) -> usize {
        self.config.horizon
    }

    fn discount(&self) -> f64 {
        self.config.discount
    }

    fn reset<R: Rng + ?Sized>(&self, rng: &mut R) -> [f64; 4] {
        let (low, high) = (self.config.initial_low, self.config.initial_high);
        std::array::from_fn(|i| low[i] + (high[i] - low[i]) * rng.random::<f64>())
    }

    fn observe(&self, state: &[f64; 4]) -> [f64; 4] {
        *state
    }

    fn step<R: Rng + ?Sized>(
        &self,
        state: &mut [f64; 4],
        action: &[f64; 1],
        _rng: &mut R,
    ) -> ope_core::Result<Transition> {
        if !action[0].is_finite() {
            return Err(ope_core::Error::InvalidAction {
                reason: format!(
                    "the cart-pole force command must be finite, got {}",
                    action[0]
                ),
            });
        }
        let h = self.config.time_step;
        let (x_acc, theta_acc) = self.accelerations(*state, self.force(action[0]));
        let [x, x_dot, theta, theta_dot] = *state;
        let x_dot = x_dot + h * x_acc;
        let theta_dot = theta_dot + h * theta_acc;
        let x = x + h * x_dot;
        let theta = theta + h * theta_dot;
        *state = [x, x_dot, theta, theta_dot];
        Ok(if x.abs() > self.config.position_limit {
            Transition {
                reward: self.config.out_of_bounds_reward,
                terminated: true,
            }
        } else {
            Transition {
                reward: theta.cos(),
                terminated: false,
            }
        })
    }
}
