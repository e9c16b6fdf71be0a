//! Acrobot swing-up (SPEC §4; rllab's `DoublePendulumEnv`, the "Acrobot Swing Up" of Duan et al.
//! 2016): a two-link pendulum hanging from a fixed pivot, actuated only at the elbow, that must
//! swing its tip up above the pivot.
//!
//! θ1 is the shoulder angle from hanging straight down, θ2 the elbow angle relative to link 1;
//! φ1 = θ1 and φ2 = θ1 + θ2 are the links' absolute angles. Link i's centre of mass is at
//! distance lc_i from its joint, and I_i is its moment of inertia **about its centre of mass**.
//!
//! # Equations of motion
//!
//! The Spong/Sutton "book" acrobot (the acrobot case study of Sutton & Barto, *Reinforcement
//! Learning: An Introduction*, 1998; gymnasium's `AcrobotEnv._dsdt` with
//! `book_or_nips = "book"`), with
//! cos(θ − π/2) written as sin θ so the gravity terms are exactly odd in the angles:
//!
//! - d1 = m1 lc1² + m2 (l1² + lc2² + 2 l1 lc2 cos θ2) + I1 + I2
//! - d2 = m2 (lc2² + l1 lc2 cos θ2) + I2
//! - ϕ2 = m2 lc2 g sin(θ1 + θ2)
//! - ϕ1 = −m2 l1 lc2 θ̇2² sin θ2 − 2 m2 l1 lc2 θ̇2 θ̇1 sin θ2 + (m1 lc1 + m2 l1) g sin θ1 + ϕ2
//! - θ̈2 = (τ + d2/d1 ϕ1 − m2 l1 lc2 θ̇1² sin θ2 − ϕ2) / (m2 lc2² + I2 − d2²/d1)
//! - θ̈1 = −(d2 θ̈2 + ϕ1)/d1
//!
//! Where I enters: gymnasium adds `LINK_MOI` to the diagonal terms exactly as I1, I2 above,
//! i.e. as the moment about each link's centre of mass (the parallel-axis theorem supplies the
//! m lc² parts). Derivation: with the kinetic energy ½ [θ̇1 θ̇2] D [θ̇1 θ̇2]ᵀ, D = [[d1, d2],
//! [d2, m2 lc2² + I2]], and the potential V = −(m1 lc1 + m2 l1) g cos θ1 − m2 lc2 g cos(θ1 + θ2),
//! Lagrange's equations are d1 θ̈1 + d2 θ̈2 + ϕ1 = 0 and d2 θ̈1 + (m2 lc2² + I2) θ̈2 +
//! m2 l1 lc2 θ̇1² sin θ2 + ϕ2 = τ; eliminating θ̈1 gives the two lines above. So a positive
//! torque increases θ2, and [`Acrobot::mechanical_energy`] = ½ θ̇ᵀ D θ̇ + V is conserved for τ = 0.
//!
//! Each action applies τ = clip(torque_scale · a, −max_torque, max_torque) for `substeps`
//! semi-implicit Euler substeps of `substep_time` (velocities first, from the accelerations at
//! the substep's start, then angles with the new velocities). Unlike gymnasium, angles are not
//! wrapped and velocities are not clipped to gymnasium's bounds (SPEC §4 does neither).
//!
//! **Speed limit** (a decision SPEC §4 does not make): after each substep's velocity update
//! the links' absolute angular speeds |φ̇1|, |φ̇2| are capped at `max_angular_speed`, default
//! 50π rad/s. That is Box2D's limit in rllab's `DoublePendulumEnv` (Box2D never rotates a body
//! by more than π/2 in one step, and rllab's world steps 0.01 s). Without it the explicit
//! integration diverges: a constant full torque (a = 1) drives the state to infinity within
//! the 50 actions, so a strong policy's roll-outs would end in NaN. A substep that stays
//! under the limit is computed exactly as without it.

use ope_core::space::Space;
use ope_core::{Environment, Transition};
use rand::{Rng, RngExt};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::error::{
    Result, check_discount, check_finite, check_horizon, check_non_negative, check_positive,
    invalid,
};

const CONTEXT: &str = "acrobot";

/// The constants of the acrobot; the defaults are SPEC §4's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AcrobotConfig {
    /// m1, the mass of link 1 (kg), 0.5.
    pub link_mass_1: f64,
    /// m2, the mass of link 2 (kg), 0.5.
    pub link_mass_2: f64,
    /// l1, the length of link 1 (m), 1.
    pub link_length_1: f64,
    /// l2, the length of link 2 (m), 1. It only places the tip; the dynamics do not use it.
    pub link_length_2: f64,
    /// lc1, the distance from the shoulder to link 1's centre of mass (m), 0.5.
    pub link_com_1: f64,
    /// lc2, the distance from the elbow to link 2's centre of mass (m), 0.5.
    pub link_com_2: f64,
    /// I1, link 1's moment of inertia about its centre of mass (kg m²), 0.0420833 (a 0.1 x 1
    /// rectangle of mass 0.5).
    pub link_inertia_1: f64,
    /// I2, link 2's moment of inertia about its centre of mass (kg m²), 0.0420833.
    pub link_inertia_2: f64,
    /// g (m/s²), 10.
    pub gravity: f64,
    /// The elbow torque is τ = clip(torque_scale · a, −max_torque, max_torque); 50.
    pub torque_scale: f64,
    /// See `torque_scale`; 50 (N m).
    pub max_torque: f64,
    /// The length of one semi-implicit Euler substep (s), 0.01.
    pub substep_time: f64,
    /// Substeps per action, 2.
    pub substeps: usize,
    /// L, the largest number of actions in an episode, 50.
    pub horizon: usize,
    /// γ, 1.
    pub discount: f64,
    /// The standard deviation of the initial absolute angles φ1, φ2 (rad), 0.1.
    pub initial_angle_std: f64,
    /// The standard deviation of the initial absolute angular velocities φ̇1, φ̇2 (rad/s), 0.01.
    pub initial_velocity_std: f64,
    /// The cap on the absolute angular speeds |φ̇1|, |φ̇2| (rad/s) after every substep, 50π
    /// (Box2D's π/2 per 0.01 s step; see the module documentation). `f64::INFINITY` disables
    /// it.
    #[serde(default = "default_max_angular_speed")]
    pub max_angular_speed: f64,
}

/// 50π rad/s: Box2D's maximum rotation of π/2 per step, for rllab's 0.01 s step.
fn default_max_angular_speed() -> f64 {
    0.5 * std::f64::consts::PI / 0.01
}

impl Default for AcrobotConfig {
    fn default() -> Self {
        Self {
            link_mass_1: 0.5,
            link_mass_2: 0.5,
            link_length_1: 1.0,
            link_length_2: 1.0,
            link_com_1: 0.5,
            link_com_2: 0.5,
            link_inertia_1: 0.0420833,
            link_inertia_2: 0.0420833,
            gravity: 10.0,
            torque_scale: 50.0,
            max_torque: 50.0,
            substep_time: 0.01,
            substeps: 2,
            horizon: 50,
            discount: 1.0,
            initial_angle_std: 0.1,
            initial_velocity_std: 0.01,
            max_angular_speed: default_max_angular_speed(),
        }
    }
}

impl AcrobotConfig {
    /// Checks every constant.
    ///
    /// # Errors
    /// [`crate::Error::InvalidParameter`] naming the field: masses, lengths, centre-of-mass
    /// distances and the substep time must be finite and positive, inertias, the maximum torque
    /// and the initial deviations finite and non-negative, g and the torque scale finite, the
    /// substeps and the horizon at least 1, the discount in \[0, 1\], and the maximum angular
    /// speed positive.
    pub fn validate(&self) -> Result<()> {
        check_positive(CONTEXT, "link_mass_1", self.link_mass_1)?;
        check_positive(CONTEXT, "link_mass_2", self.link_mass_2)?;
        check_positive(CONTEXT, "link_length_1", self.link_length_1)?;
        check_positive(CONTEXT, "link_length_2", self.link_length_2)?;
        check_positive(CONTEXT, "link_com_1", self.link_com_1)?;
        check_positive(CONTEXT, "link_com_2", self.link_com_2)?;
        check_non_negative(CONTEXT, "link_inertia_1", self.link_inertia_1)?;
        check_non_negative(CONTEXT, "link_inertia_2", self.link_inertia_2)?;
        check_finite(CONTEXT, "gravity", self.gravity)?;
        check_finite(CONTEXT, "torque_scale", self.torque_scale)?;
        check_non_negative(CONTEXT, "max_torque", self.max_torque)?;
        check_positive(CONTEXT, "substep_time", self.substep_time)?;
        if self.substeps == 0 {
            return Err(invalid(
                CONTEXT,
                "substeps",
                "must be at least 1, got 0".to_string(),
            ));
        }
        check_horizon(CONTEXT, self.horizon)?;
        check_discount(CONTEXT, self.discount)?;
        check_non_negative(CONTEXT, "initial_angle_std", self.initial_angle_std)?;
        check_non_negative(CONTEXT, "initial_velocity_std", self.initial_velocity_std)?;
        if self.max_angular_speed.is_nan() || self.max_angular_speed <= 0.0 {
            return Err(invalid(
                CONTEXT,
                "max_angular_speed",
                format!(
                    "must be positive (or infinite), got {}",
                    self.max_angular_speed
                ),
            ));
        }
        Ok(())
    }
}

/// The acrobot, an [`Environment`] with state [θ1, θ2, θ̇1, θ̇2] (angles not wrapped),
/// observation [sin φ1, cos φ1, φ̇1, sin φ2, cos φ2, φ̇2] (φ1 = θ1, φ2 = θ1 + θ2) and action `[a]`,
/// the torque command before scaling and clipping.
///
/// - [`reset`](Environment::reset) draws φ1, φ2, φ̇1, φ̇2 in that order, each
///   `std · rng.sample(StandardNormal)`, and converts them to θ1 = φ1, θ2 = φ2 − φ1,
///   θ̇1 = φ̇1, θ̇2 = φ̇2 − φ̇1.
/// - [`step`](Environment::step) consumes no random numbers and never ends the episode. Its
///   reward is −‖tip − (0, l1 + l2)‖ after the action, with the tip at
///   (l1 sin φ1 + l2 sin φ2, −l1 cos φ1 − l2 cos φ2) from the pivot: 0 upright, −4 hanging with
///   the default lengths. (rllab flips the sign of one term of the tip's x; SPEC §4 decides for
///   the geometrically correct tip.)
///
/// ```
/// use ope_core::{Environment, seeding::rng_for};
/// use ope_envs::Acrobot;
///
/// let acrobot = Acrobot::default();
/// let mut rng = rng_for(0, &[0]);
/// let mut state = [0.0; 4]; // hanging at rest
/// let transition = acrobot.step(&mut state, &[0.0], &mut rng)?;
/// assert_eq!(transition.reward, -4.0);
/// assert_eq!(state, [0.0; 4]);
/// # Ok::<(), ope_core::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Acrobot {
    config: AcrobotConfig,
}

impl Default for Acrobot {
    /// SPEC §4's acrobot.
    fn default() -> Self {
        Self {
            config: AcrobotConfig::default(),
        }
    }
}

impl Acrobot {
    /// The acrobot with the given constants.
    ///
    /// # Errors
    /// As [`AcrobotConfig::validate`].
    pub fn new(config: AcrobotConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The constants.
    pub fn config(&self) -> &AcrobotConfig {
        &self.config
    }

    /// [g_min, g_max], bounds on the return of any episode: the tip is within l1 + l2 of the
    /// pivot and the target (0, l1 + l2) as far from it, so every reward lies in
    /// [−2(l1 + l2), 0] and g in [−2(l1 + l2) Σ_t γ^t, 0]: [−200, 0] with the defaults. The
    /// bounded interval methods (`ope_core::intervals`) need it for Monte Carlo.
    ///
    /// ```
    /// use ope_envs::{Acrobot, AcrobotConfig};
    /// let env = Acrobot::new(AcrobotConfig::default())?;
    /// assert_eq!(env.return_range(), [-200.0, 0.0]);
    /// # Ok::<(), ope_envs::Error>(())
    /// ```
    pub fn return_range(&self) -> [f64; 2] {
        let c = &self.config;
        let steps: f64 = (0..c.horizon).map(|t| c.discount.powi(t as i32)).sum();
        [-2.0 * (c.link_length_1 + c.link_length_2) * steps, 0.0]
    }

    /// The elbow torque τ = clip(torque_scale · a, −max_torque, max_torque) of action a.
    pub fn torque(&self, action: f64) -> f64 {
        (self.config.torque_scale * action).clamp(-self.config.max_torque, self.config.max_torque)
    }

    /// The diagonal-and-coupling terms (d1, d2, m2 lc2² + I2) of the mass matrix at elbow angle θ2.
    fn mass_matrix(&self, theta2: f64) -> (f64, f64, f64) {
        let c = &self.config;
        let (m1, m2, l1) = (c.link_mass_1, c.link_mass_2, c.link_length_1);
        let (lc1, lc2) = (c.link_com_1, c.link_com_2);
        let cos2 = theta2.cos();
        let d1 = m1 * lc1 * lc1
            + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * cos2)
            + c.link_inertia_1
            + c.link_inertia_2;
        let d2 = m2 * (lc2 * lc2 + l1 * lc2 * cos2) + c.link_inertia_2;
        let d22 = m2 * lc2 * lc2 + c.link_inertia_2;
        (d1, d2, d22)
    }

    /// (θ̈1, θ̈2) at `state` under elbow torque `torque`: the "book" equations of the module doc.
    fn accelerations(
        &self,
        [theta1, theta2, dtheta1, dtheta2]: [f64; 4],
        torque: f64,
    ) -> (f64, f64) {
        let c = &self.config;
        let (m1, m2, l1) = (c.link_mass_1, c.link_mass_2, c.link_length_1);
        let (lc1, lc2, g) = (c.link_com_1, c.link_com_2, c.gravity);
        let (d1, d2, d22) = self.mass_matrix(theta2);
        let sin2 = theta2.sin();
        let phi2 = m2 * lc2 * g * (theta1 + theta2).sin();
        let phi1 = -m2 * l1 * lc2 * dtheta2 * dtheta2 * sin2
            - 2.0 * m2 * l1 * lc2 * dtheta2 * dtheta1 * sin2
            + (m1 * lc1 + m2 * l1) * g * theta1.sin()
            + phi2;
        let ddtheta2 = (torque + d2 / d1 * phi1 - m2 * l1 * lc2 * dtheta1 * dtheta1 * sin2 - phi2)
            / (d22 - d2 * d2 / d1);
        let ddtheta1 = -(d2 * ddtheta2 + phi1) / d1;
        (ddtheta1, ddtheta2)
    }

    /// The mechanical energy ½ θ̇ᵀ D(θ2) θ̇ − (m1 lc1 + m2 l1) g cos θ1 − m2 lc2 g cos(θ1 + θ2)
    /// (potential measured from the pivot's height), conserved by the equations of motion
    /// when τ = 0 (by the integrator only approximately).
    pub fn mechanical_energy(&self, state: &[f64; 4]) -> f64 {
        let c = &self.config;
        let [theta1, theta2, dtheta1, dtheta2] = *state;
        let (d1, d2, d22) = self.mass_matrix(theta2);
        let kinetic =
            0.5 * d1 * dtheta1 * dtheta1 + d2 * dtheta1 * dtheta2 + 0.5 * d22 * dtheta2 * dtheta2;
        let potential = -(c.link_mass_1 * c.link_com_1 + c.link_mass_2 * c.link_length_1)
            * c.gravity
            * theta1.cos()
            - c.link_mass_2 * c.link_com_2 * c.gravity * (theta1 + theta2).cos();
        kinetic + potential
    }

    /// The reward −‖tip − (0, l1 + l2)‖ at `state`.
    pub fn reward(&self, state: &[f64; 4]) -> f64 {
        let (l1, l2) = (self.config.link_length_1, self.config.link_length_2);
        let (phi1, phi2) = (state[0], state[0] + state[1]);
        let tip_x = l1 * phi1.sin() + l2 * phi2.sin();
        let tip_y = -l1 * phi1.cos() - l2 * phi2.cos();
        -tip_x.hypot(tip_y - (l1 + l2))
    }
}

impl Environment for Acrobot {
    type Observation = [f64; 6];
    type Action = [f64; 1];
    type State = [f64; 4];

    fn observation_space(&self) -> Option<Space> {
        Some(Space::Continuous(6))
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
        let (angle_std, velocity_std) = (
            self.config.initial_angle_std,
            self.config.initial_velocity_std,
        );
        let mut normal = || rng.sample::<f64, _>(StandardNormal);
        let phi1 = angle_std * normal();
        let phi2 = angle_std * normal();
        let dphi1 = velocity_std * normal();
        let dphi2 = velocity_std * normal();
        [phi1, phi2 - phi1, dphi1, dphi2 - dphi1]
    }

    fn observe(&self, state: &[f64; 4]) -> [f64; 6] {
        let [theta1, theta2, dtheta1, dtheta2] = *state;
        let (sin1, cos1) = theta1.sin_cos();
        let (sin2, cos2) = (theta1 + theta2).sin_cos();
        [sin1, cos1, dtheta1, sin2, cos2, dtheta1 + dtheta2]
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
                    "the acrobot torque command must be finite, got {}",
                    action[0]
                ),
            });
        }
        let torque = self.torque(action[0]);
        let dt = self.config.substep_time;
        for _ in 0..self.config.substeps {
            let (ddtheta1, ddtheta2) = self.accelerations(*state, torque);
            let [theta1, theta2, dtheta1, dtheta2] = *state;
            let mut dtheta1 = dtheta1 + dt * ddtheta1;
            let mut dtheta2 = dtheta2 + dt * ddtheta2;
            let limit = self.config.max_angular_speed;
            let dphi2 = dtheta1 + dtheta2;
            if dtheta1.abs() > limit || dphi2.abs() > limit {
                // Only then recompute θ̇2 from the capped absolute speeds, so that a substep
                // under the limit keeps its bits.
                let dphi1 = dtheta1.clamp(-limit, limit);
                dtheta1 = dphi1;
                dtheta2 = dphi2.clamp(-limit, limit) - dphi1;
            }
            *state = [
                theta1 + dt * dtheta1,
                theta2 + dt * dtheta2,
                dtheta1,
                dtheta2,
            ];
        }
        Ok(Transition {
            reward: self.reward(state),
            terminated: false,
        })
    }
}
