//! Imagination-Limited Q-learning (Liu et al., IJCAI 2025), Algorithm 1.
//!
//! Critics learn in-sample transitions with the Bellman target (Eq. 12) and out-of-sample
//! actions `a_oos ~ pi(.|s)` with `min(y_img, y_lmt) + delta` (Eq. 13): the value imagined
//! through the dynamics model (Eq. 14), limited by the best value of behavior actions sampled
//! from the diffusion model (Eq. 15). The two parts are weighted by eta (Eq. 11). The actor is
//! SAC's (Eq. 16).
//!
//! An imagined next state that fails the env's healthy test ends the episode there, as MOPO's
//! termination functions make its model rollouts end: Eq. 14 then bootstraps nothing, as Eq. 12
//! does not on a dataset terminal. Without this, an action that makes the hopper fall would be
//! valued by the critics' extrapolation at fallen states, which they are never trained on.

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::algos::actor_critic::{ActorCritic, q, twin_mse};
use crate::algos::learner::{Learner, RunConfig, Stats, cosine_factor, first_failure, learning_rates, widths};
use crate::algos::nets::{Precision, frozen};
use crate::checkpoint::{CheckpointError, Tensors};
use crate::data::batch::Batch;
use crate::pretrain::diffusion::{DiffusionBehavior, DiffusionConfig};
use crate::pretrain::dynamics::{Dynamics, DynamicsConfig};
use crate::rng::{Subset, TrainRng, rows_of};
use ilq_sim::Healthy;

/// Which parts of the OOD target are used (the paper's ablations, Sec. 5.4).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OodTarget {
    /// min(y_img, y_lmt) + delta (ILQ).
    ImaginationLimited,
    /// Without imagination: y_lmt + delta.
    LimitationOnly,
    /// Without limitation: y_img + delta.
    ImaginationOnly,
}

/// The imagined successor of Eq. 14: a draw from a random elite's Gaussian (MOPO's rollouts), or
/// that elite's mean (MOPO's `deterministic` mode).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ImaginedSuccessor {
    Sampled,
    Mean,
}

/// What Eq. 12's in-sample target bootstraps from at the next state s'.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InSampleBootstrap {
    /// The target critics' min at the policy's action, min_j Q_j^-(s', a'), a' ~ pi(.|s') (Eq. 12).
    Policy,
    /// The larger of that and Eq. 15's limitation value at s' (the best of its M behavior
    /// actions), so that the OOD term's pessimism at the policy's action does not pass into the
    /// data's values through the bootstrap. A deviation to test (results/ilq-diagnosis.md,
    /// Session 33).
    BehaviorFloor,
}

/// Where the M behavior actions of the limitation value (Eq. 15) come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BehaviorSamples {
    /// Drawn once per dataset state after pre-training and reused at every step.
    Stored,
    /// Drawn afresh from the diffusion model at every step, as Algorithm 1 (line 9) does.
    Fresh,
}

/// The arithmetic of the update's no-grad forward passes (targets, the imagined step, the
/// limitation value, fresh behavior samples); the critics and the actor always learn in f32.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FrozenPrecision {
    /// bf16 where the CPU computes it fast (`system::fast_bf16`), f32 elsewhere.
    Auto,
    F32,
    Bf16,
}

impl FrozenPrecision {
    pub fn resolve(self, device: Device) -> Precision {
        match self {
            FrozenPrecision::Auto if crate::system::fast_bf16(device) => Precision::Bf16,
            FrozenPrecision::Auto | FrozenPrecision::F32 => Precision::F32,
            FrozenPrecision::Bf16 => Precision::Bf16,
        }
    }
}

/// Every ILQ hyperparameter, with the paper's defaults (Table 5); per-task values (eta, delta,
/// learning rates, reward penalty) live in `trainer/configs/<task>.toml` (Tables 6-8).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IlqConfig {
    /// Trade-off factor eta between in-sample and OOD losses (Eq. 11), in [0, 1].
    pub eta: f64,
    /// Offset delta added to the OOD target (Eq. 13).
    pub delta: f64,
    /// Behavior actions sampled per state for the limitation value, M (10).
    pub m_samples: usize,
    /// Hidden widths of the actor and of each critic (256, 256, 256).
    pub hidden: Vec<i64>,
    /// Critic learning rate (5e-4; 3e-4 for hopper-r, hopper-mr, walker2d-mr).
    pub critic_lr: f64,
    /// Actor learning rate (3e-4; 1e-4 for hopper-r, hopper-mr, walker2d-mr).
    pub actor_lr: f64,
    /// Entropy term of the SAC actor and targets (true for the MuJoCo tasks).
    pub entropy: bool,
    /// Whether the targets (Eqs. 12, 14) carry SAC's -alpha log pi(a'|s') when `entropy` is on
    /// (true). The paper writes them without it and says only "Entropy: True"; SAC's soft
    /// backup has it.
    pub entropy_backup: bool,
    /// Learning rate of the entropy temperature (3e-4, SAC).
    pub alpha_lr: f64,
    /// Entropy target; `None` means -act_dim (SAC).
    pub target_entropy: Option<f64>,
    /// Discount gamma (0.99).
    pub gamma: f64,
    /// Target-critic update rate tau (0.005).
    pub tau: f64,
    /// Minibatch size (256).
    pub batch_size: usize,
    /// MOPO reward penalty lambda on imagined rewards (2 for hopper-m, walker2d-mr; 1 for
    /// hopper-r, hopper-mr, walker2d-m; 0 elsewhere).
    pub reward_penalty: f64,
    /// The OOD target (ablations).
    pub ood_target: OodTarget,
    /// OOD actions drawn from the policy per state (1; the paper does not say; MCQ draws 10).
    pub ood_actions: usize,
    /// Whether OOD actions are drawn at the batch's next states s' too (false; the paper does
    /// not say; MCQ does). Stored behavior samples serve s' from the row that holds it; an s'
    /// that no dataset row holds (a terminal's, a timeout's) is left out of the OOD term there.
    pub ood_next_states: bool,
    /// Steps of the imagined rollout behind y_img (1: Eq. 14, one step through the dynamics
    /// model and then the target critics). More follows the policy through the model, with SAC's
    /// soft backup and the healthy test at every step, before bootstrapping: a deviation from
    /// the paper, which lets y_img see a fall that one step cannot.
    pub imagination_steps: usize,
    /// Whether the imagined reward and next state are drawn from the elite's Gaussian
    /// (`sampled`, MOPO's practice) or are its mean (`mean`, MOPO's deterministic mode). The
    /// paper does not say.
    pub imagined_successor: ImaginedSuccessor,
    /// Where the behavior actions of Eq. 15 come from (stored).
    pub behavior_samples: BehaviorSamples,
    /// What the in-sample target bootstraps from at s' (`policy`: Eq. 12). With
    /// `behavior-floor` and stored behavior samples, an s' that no dataset row holds (a
    /// timeout's) bootstraps as Eq. 12.
    pub in_sample_bootstrap: InSampleBootstrap,
    /// `None` (the paper's practice, u = pi in Eq. 11): every policy action takes the OOD
    /// target. Some(r): a policy action within r (the largest difference over the action's
    /// dimensions) of one of its state's M behavior samples counts as in the behavior's support
    /// and is left out of Eq. 11's OOD term, as the ILB operator (Eq. 8) gives the OOD target only
    /// where beta(a|s) = 0. A deviation to test (results/ilq-diagnosis.md, session 18).
    pub ood_support_radius: Option<f64>,
    /// Whether Eq. 11's OOD term counts only the OOD values above their target (false: the
    /// paper's squared error both ways). MCQ's code zeroes the error where Q(s, a_oos) <= y_ood,
    /// so the term pushes OOD values down and never pulls them up. A deviation to test.
    pub ood_hinge: bool,
    /// The precision of the no-grad forward passes (auto: bf16 on CPUs with AVX512-BF16).
    pub frozen_precision: FrozenPrecision,
    /// Cosine learning-rate schedule (the paper: Adroit only).
    pub cosine_schedule: bool,
    /// Layer normalisation in the critics' hidden layers (false; the paper does not say).
    pub critic_layer_norm: bool,
    /// The run's schedule (the `[run]` table).
    pub run: RunConfig,
    /// The dynamics ensemble of the imagined step (the `[dynamics]` table).
    pub dynamics: DynamicsConfig,
    /// The behavior diffusion model of the limitation value (Eq. 8, the `[diffusion]` table).
    pub diffusion: DiffusionConfig,
}

impl Default for IlqConfig {
    fn default() -> Self {
        IlqConfig {
            eta: 0.9,
            delta: 0.0,
            m_samples: 10,
            hidden: vec![256, 256, 256],
            critic_lr: 5e-4,
            actor_lr: 3e-4,
            entropy: true,
            entropy_backup: true,
            alpha_lr: 3e-4,
            target_entropy: None,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 256,
            reward_penalty: 0.0,
            ood_target: OodTarget::ImaginationLimited,
            ood_actions: 1,
            ood_next_states: false,
            imagination_steps: 1,
            imagined_successor: ImaginedSuccessor::Sampled,
            behavior_samples: BehaviorSamples::Stored,
            in_sample_bootstrap: InSampleBootstrap::Policy,
            ood_support_radius: None,
            ood_hinge: false,
            frozen_precision: FrozenPrecision::Auto,
            cosine_schedule: false,
            critic_layer_norm: false,
            run: RunConfig::default(),
            dynamics: DynamicsConfig::default(),
            diffusion: DiffusionConfig::default(),
        }
    }
}

impl IlqConfig {
    pub fn validate(&self) -> Result<(), String> {
        first_failure([
            ((0.0..=1.0).contains(&self.eta), format!("eta = {}: expected a value in [0, 1]", self.eta)),
            (self.delta.is_finite(), format!("delta = {}: expected a finite number", self.delta)),
            (self.m_samples >= 1, "m_samples = 0: expected at least 1 sampled behavior action".into()),
            widths(&self.hidden),
            learning_rates(&[("critic_lr", self.critic_lr), ("actor_lr", self.actor_lr), ("alpha_lr", self.alpha_lr)]),
            ((0.0..1.0).contains(&self.gamma), format!("gamma = {}: expected a value in [0, 1)", self.gamma)),
            (self.tau > 0.0 && self.tau <= 1.0, format!("tau = {}: expected a value in (0, 1]", self.tau)),
            (self.batch_size >= 1, "batch_size = 0: expected at least 1".into()),
            (self.reward_penalty >= 0.0, format!("reward_penalty = {}: expected a value >= 0", self.reward_penalty)),
            (self.ood_actions >= 1, "ood_actions = 0: expected at least 1 OOD action per state".into()),
            (self.imagination_steps >= 1, "imagination_steps = 0: expected at least 1 imagined step".into()),
            (
                self.ood_support_radius.is_none_or(|r| r > 0.0 && r.is_finite()),
                format!("ood_support_radius = {}: expected a positive number", self.ood_support_radius.unwrap_or_default()),
            ),
        ])
    }
}

/// Eq. 12 on a dataset transition, Eq. 14 on an imagined one:
/// r + gamma (1 - d) (min_j Q_j^-(s', a') - alpha log pi(a'|s')), a' ~ pi(s').
pub fn bellman_target(reward: &Tensor, done: &Tensor, q_next_min: &Tensor, logp_next: &Tensor, alpha: f64, gamma: f64) -> Tensor {
    reward + (1.0 - done) * (q_next_min - logp_next * alpha) * gamma
}

/// 1 where an imagined next observation `[B, obs]` fails the healthy test, else 0.
pub fn imagined_terminal(healthy: Option<Healthy>, next_obs: &Tensor) -> Tensor {
    let n = next_obs.size()[0];
    let Some(h) = healthy else { return Tensor::zeros([n], (Kind::Float, next_obs.device())) };
    let within = |x: &Tensor, (lo, hi): (f64, f64)| x.gt(lo).logical_and(&x.lt(hi));
    let mut ok = within(&next_obs.select(1, 0), h.z).logical_and(&within(&next_obs.select(1, 1), h.angle));
    if let Some(m) = h.state_abs {
        let rest = next_obs.narrow(1, 1, next_obs.size()[1] - 1);
        ok = ok.logical_and(&within(&rest, (-m, m)).all_dim(1, false));
    }
    ok.logical_not().to_kind(Kind::Float)
}

/// Eq. 15: min_j max_m Q_j^-(s, a_m) over behavior samples, from Q-values `[2, B, M]`.
pub fn limitation_value(q_behavior: &Tensor) -> Tensor {
    q_behavior.amax(&[-1i64][..], false).amin(&[0i64][..], false)
}

/// 1 where the imagined value is the smaller side of Eq. 13's min (y_img < y_lmt), else 0.
pub fn img_binds(y_img: &Tensor, y_lmt: &Tensor) -> Tensor {
    y_img.lt_tensor(y_lmt).to_kind(Kind::Float)
}

/// Eq. 13 and the ablations.
pub fn ood_target(y_img: &Tensor, y_lmt: &Tensor, delta: f64, which: OodTarget) -> Tensor {
    match which {
        OodTarget::ImaginationLimited => y_img.minimum(y_lmt) + delta,
        OodTarget::LimitationOnly => y_lmt + delta,
        OodTarget::ImaginationOnly => y_img + delta,
    }
}

/// Eq. 11 for each of the twin critics, summed: eta E[(Q(s,a) - y_in)^2] + (1 - eta) E[(Q(s,a_oos) - y_ood)^2].
/// `q_ood` and `y_ood` hold the OOD rows that take their target, of `ood_total` OOD rows in
/// all: the OOD mean runs over every row, so the term shrinks with the share of rows left out
/// (their errors count as 0). With `hinge` an OOD error counts only where Q(s,a_oos) > y_ood
/// (`ood_hinge`).
pub fn critic_loss(q_in: &Tensor, y_in: &Tensor, q_ood: &Tensor, y_ood: &Tensor, ood_total: i64, eta: f64, hinge: bool) -> Tensor {
    let error = q_ood - y_ood.unsqueeze(0);
    let error = if hinge { error.clamp_min(0.0) } else { error };
    let ood = error.square().sum(Kind::Float) / ood_total as f64;
    twin_mse(q_in, y_in) * eta + ood * (1.0 - eta)
}

/// Which OOD rows `Ilq::targets` computes the imagined and limitation values of.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TargetRows {
    /// Every row (the checks, which look at the rows left out too).
    All,
    /// The rows that take the OOD target (the update: the others are left out of Eq. 11, so
    /// their values would go unused). Their values are those `All` gives them, from the same draws.
    Taken,
}

/// 1 for each policy action farther than `radius` (the largest difference over the action's
/// dimensions) from every behavior sample of its state, else 0; `a_oos` `[R, act]`,
/// `behavior` `[R, M, act]`.
pub fn outside_support(a_oos: &Tensor, behavior: &Tensor, radius: f64) -> Tensor {
    (a_oos.unsqueeze(1) - behavior).abs().amax(&[-1i64][..], false).amin(&[-1i64][..], false).gt(radius).to_kind(Kind::Float)
}

/// What Eqs. 12-15 give for a minibatch: the in-sample target per row, and per OOD row its
/// state and action, (with `ood_support_radius`) whether it lies outside the behavior's support,
/// and which rows take the OOD target (1) or are left out of it (0; `None`: all take it); then,
/// for the OOD rows `computed` (`None`: every row), the imagined and limitation values and the
/// OOD target.
pub struct Targets {
    pub y_in: Tensor,
    pub s_ood: Tensor,
    pub a_oos: Tensor,
    /// The OOD rows (indices) that `img`, `y_lmt` and `y_ood` hold, with `TargetRows::Taken`.
    pub computed: Option<Subset>,
    /// Eq. 14's value and its parts.
    pub img: ImaginedValue,
    pub y_lmt: Tensor,
    pub y_ood: Tensor,
    pub outside: Option<Tensor>,
    pub ood_rows: Option<Tensor>,
    /// With `InSampleBootstrap::BehaviorFloor`: 1 where the floor lifts the in-sample target's
    /// bootstrap (Eq. 15 at s' above the policy's value there), else 0, `[B]`.
    pub floor_lifts: Option<Tensor>,
}

/// Eq. 14's value at OOD rows and where it comes from: the first imagined step's reward as the
/// model gives it, MOPO's penalty taken off it (lambda times the ensemble's uncertainty) and
/// whether its state fails the healthy test (1); and the target critics' min at the last
/// imagined state and the policy's action there, which y_img bootstraps from.
pub struct ImaginedValue {
    pub y_img: Tensor,
    pub reward: Tensor,
    pub penalty: Tensor,
    pub done: Tensor,
    pub q_last: Tensor,
}

/// The behavior actions of Eq. 15, as a run holds them.
pub enum Behavior {
    /// M samples for each dataset state, drawn once: `samples` `[N, M, act]`, and `successor`
    /// `[N]` (int64), the row whose state is row i's next state, or -1 where no row holds it
    /// (`Transitions::successor_rows`), for the OOD actions at s'.
    Stored { samples: Tensor, successor: Tensor },
    /// The frozen diffusion model, sampled at every step (boxed: it is far larger than a tensor handle).
    Fresh(Box<DiffusionBehavior>),
}

impl Behavior {
    /// The M behavior actions `[S, M, act]` at the OOD states `states` (`ood_states`: the
    /// states of the dataset rows `idx`, then with `next` their next states); and where stored
    /// samples leave some next states without any, `[S]` with 1 for the states that have them
    /// and 0 for those that do not (their samples are another row's, to be left out).
    pub fn actions(&self, states: &Tensor, idx: &Tensor, next: bool, m: usize, rng: &mut TrainRng) -> (Tensor, Option<Tensor>) {
        match self {
            Behavior::Stored { samples, successor } => {
                let at_s = samples.index_select(0, idx);
                if !next {
                    return (at_s, None);
                }
                let (at_next, known) = successor_samples(samples, successor, idx);
                (Tensor::cat(&[at_s, at_next], 0), Some(Tensor::cat(&[known.ones_like(), known], 0)))
            }
            Behavior::Fresh(d) => (d.sample_per_state(states, m, rng), None),
        }
    }

    /// The M behavior actions `[B, M, act]` at `next_obs`, the next states of the dataset rows
    /// `idx`; stored samples come with `[B]`, 1 where a row holds that next state and 0 where
    /// none does (the samples there are another row's, to be left out).
    pub fn at_next_states(&self, next_obs: &Tensor, idx: &Tensor, m: usize, rng: &mut TrainRng) -> (Tensor, Option<Tensor>) {
        match self {
            Behavior::Stored { samples, successor } => {
                let (at_next, known) = successor_samples(samples, successor, idx);
                (at_next, Some(known))
            }
            Behavior::Fresh(d) => (d.sample_per_state(next_obs, m, rng), None),
        }
    }

    /// One draw from `diffusion` at the batch `b`'s states (and with `next` at its next
    /// states), stored as rows 0..B (and B..2B, row i's successor B + i), with the batch's own
    /// rows 0..B as `idx`: the same samples for every computation of targets on that batch.
    pub fn drawn_once(diffusion: &DiffusionBehavior, b: &Batch, next: bool, m: usize, rng: &mut TrainRng) -> (Behavior, Tensor) {
        let n = b.obs.size()[0];
        let device = b.obs.device();
        let samples = diffusion.sample_per_state(&ood_states(b, next), m, rng);
        let none = Tensor::full([n], -1, (Kind::Int64, device));
        let successor = if next { Tensor::cat(&[Tensor::arange_start(n, 2 * n, (Kind::Int64, device)), none], 0) } else { none };
        (Behavior::Stored { samples, successor }, Tensor::arange(n, (Kind::Int64, device)))
    }
}

/// Stored samples at the next states of rows `idx`, from the rows that hold them, and `[B]` with
/// 1 where one does.
fn successor_samples(samples: &Tensor, successor: &Tensor, idx: &Tensor) -> (Tensor, Tensor) {
    let succ = successor.index_select(0, idx);
    (samples.index_select(0, &succ.clamp_min(0)), succ.ge(0).to_kind(Kind::Float))
}

/// The states that OOD actions are drawn at: the batch's, then with `next` its next states.
pub fn ood_states(b: &Batch, next: bool) -> Tensor {
    if next { Tensor::cat(&[&b.obs, &b.next_obs], 0) } else { b.obs.shallow_clone() }
}

pub struct Ilq {
    pub cfg: IlqConfig,
    pub ac: ActorCritic,
    /// `cfg.frozen_precision` on this device.
    pub precision: Precision,
}

impl Ilq {
    pub fn new(cfg: IlqConfig, obs_dim: i64, act_dim: i64, device: Device) -> Ilq {
        let ac = ActorCritic::new(obs_dim, act_dim, &cfg.hidden, (cfg.actor_lr, cfg.critic_lr, cfg.alpha_lr), cfg.critic_layer_norm, device);
        let precision = cfg.frozen_precision.resolve(device);
        Ilq { cfg, ac, precision }
    }

    /// The temperature, or 0 without the entropy term.
    fn alpha(&self) -> Tensor {
        if self.cfg.entropy { self.ac.alpha() } else { Tensor::zeros([1], (Kind::Float, self.ac.device)) }
    }

    /// The temperature of the targets' soft backup (0 without `entropy_backup`).
    pub fn backup_alpha(&self) -> f64 {
        if self.cfg.entropy_backup { self.alpha().double_value(&[0]) } else { 0.0 }
    }

    /// Sets the learning rates for step `step` of `cfg.run.steps` (cosine decay when enabled).
    fn schedule(&mut self, step: usize) {
        if self.cfg.cosine_schedule {
            let f = cosine_factor(step, self.cfg.run.steps);
            self.ac.actor_opt.lr = self.cfg.actor_lr * f;
            self.ac.critic_opt.lr = self.cfg.critic_lr * f;
        }
    }

    /// The targets of one iteration of Algorithm 1 (Eqs. 12-15) on the minibatch `b` of dataset
    /// rows `idx`, with the no-grad forward passes in `precision`.
    /// `healthy` is the env's termination test for imagined states (`None`: never terminates).
    // Each argument is one of Algorithm 1's inputs; a struct of them would only rename them.
    #[allow(clippy::too_many_arguments)]
    pub fn targets(
        &self,
        b: &Batch,
        idx: &Tensor,
        behavior: &Behavior,
        dynamics: &Dynamics,
        healthy: Option<Healthy>,
        precision: Precision,
        which: TargetRows,
        rng: &mut TrainRng,
    ) -> Targets {
        let n = b.obs.size()[0];
        let alpha_v = self.backup_alpha();
        let (cfg, ac) = (&self.cfg, &self.ac);
        frozen(precision, || {
            // Eq. 12.
            let (a2, logp2) = ac.actor.sample(&b.next_obs, &ac.noise(n, rng));
            let q2 = q(&ac.target.net, &b.next_obs, &a2).amin(&[0i64][..], false);
            let m = cfg.m_samples;
            let (q2, floor_lifts) = match cfg.in_sample_bootstrap {
                InSampleBootstrap::Policy => (q2, None),
                InSampleBootstrap::BehaviorFloor => {
                    let (samples, known) = behavior.at_next_states(&b.next_obs, idx, m, rng);
                    let obs_m = b.next_obs.unsqueeze(1).expand([n, m as i64, -1], false);
                    let lmt = limitation_value(&q(&ac.target.net, &obs_m, &samples));
                    let floor = match known {
                        Some(k) => lmt.where_self(&k.to_kind(Kind::Bool), &q2),
                        None => lmt,
                    };
                    (q2.maximum(&floor), Some(floor.gt_tensor(&q2).to_kind(Kind::Float)))
                }
            };
            let y_in = bellman_target(&b.rew, &b.done, &q2, &logp2, alpha_v, cfg.gamma);
            // OOD actions from the current policy: ood_actions per state, at s (and s').
            let states = ood_states(b, cfg.ood_next_states);
            let k = cfg.ood_actions as i64;
            let s_ood = if k > 1 { states.repeat_interleave_self_int(k, 0, None) } else { states.shallow_clone() };
            let rows = s_ood.size()[0];
            let (a_oos, _) = ac.actor.sample(&s_ood, &ac.noise(rows, rng));
            // The M behavior samples of each state (Eq. 15), shared by its OOD actions; which rows
            // they leave in the OOD term.
            let (behavior, known) = behavior.actions(&states, idx, cfg.ood_next_states, m, rng);
            let per_action = |t: &Tensor| if k > 1 { t.repeat_interleave_self_int(k, 0, None) } else { t.shallow_clone() };
            let outside = cfg.ood_support_radius.map(|radius| outside_support(&a_oos, &per_action(&behavior), radius));
            let ood_rows = match (&outside, known.as_ref().map(per_action)) {
                (Some(o), Some(k)) => Some(o * k),
                (o, k) => o.as_ref().map(Tensor::shallow_clone).or(k),
            };
            let computed = match (which, &ood_rows) {
                (TargetRows::Taken, Some(taken)) => Some(Subset { of: rows, rows: taken.nonzero().squeeze_dim(1) }),
                _ => None,
            };
            let (state, action) = (rows_of(computed.as_ref(), &s_ood), rows_of(computed.as_ref(), &a_oos));
            let img = self.imagined(&state, &action, rows, computed.as_ref(), dynamics, healthy, alpha_v, rng);
            // Eq. 15: per state, then per OOD action; or per computed row from its state.
            let (at, behavior) = match &computed {
                None => (states.shallow_clone(), behavior),
                Some(c) => {
                    let state_of = c.rows.floor_divide_scalar(k);
                    (states.index_select(0, &state_of), behavior.index_select(0, &state_of))
                }
            };
            let obs_m = at.unsqueeze(1).expand([at.size()[0], m as i64, -1], false);
            let y_lmt = limitation_value(&q(&ac.target.net, &obs_m, &behavior));
            let y_lmt = if computed.is_some() { y_lmt } else { per_action(&y_lmt) };
            let y_ood = ood_target(&img.y_img, &y_lmt, cfg.delta, cfg.ood_target);
            Targets { y_in, s_ood, a_oos, computed, img, y_lmt, y_ood, outside, ood_rows, floor_lifts }
        })
    }

    /// Eq. 14 at the OOD rows `computed` of `rows` (`state`, `action`: those rows only):
    /// imagined steps through the dynamics model, rewards penalised as MOPO, then backed up from
    /// the last one: y_h = r_h + gamma (1 - d_h) (y_{h+1} - alpha log pi). The policy's noise is
    /// drawn for all `rows`, so that a subset takes the draws the full batch would; `alpha_v`
    /// is the soft backup's temperature (`backup_alpha`). Call it in `frozen` (no gradients).
    #[allow(clippy::too_many_arguments)]
    pub fn imagined(
        &self,
        state: &Tensor,
        action: &Tensor,
        rows: i64,
        computed: Option<&Subset>,
        dynamics: &Dynamics,
        healthy: Option<Healthy>,
        alpha_v: f64,
        rng: &mut TrainRng,
    ) -> ImaginedValue {
        let (cfg, ac) = (&self.cfg, &self.ac);
        let (mut state, mut action) = (state.shallow_clone(), action.shallow_clone());
        let mut steps = Vec::with_capacity(cfg.imagination_steps);
        let mut first = None;
        for _ in 0..cfg.imagination_steps {
            let img = dynamics.step_rows(&state, &action, cfg.imagined_successor == ImaginedSuccessor::Sampled, computed, rng);
            let penalty = img.uncertainty * cfg.reward_penalty;
            let r_hat = &img.reward - &penalty;
            let done = imagined_terminal(healthy, &img.next_obs);
            let (a_next, logp_next) = ac.actor.sample(&img.next_obs, &rows_of(computed, &ac.noise(rows, rng)));
            first.get_or_insert_with(|| (img.reward, penalty, done.shallow_clone()));
            steps.push((r_hat, done, logp_next));
            (state, action) = (img.next_obs, a_next);
        }
        let (reward, penalty, done) = first.expect("validated: imagination_steps >= 1");
        let q_last = q(&ac.target.net, &state, &action).amin(&[0i64][..], false);
        let y_img = steps.iter().rev().fold(q_last.shallow_clone(), |y, (r_hat, done, logp)| bellman_target(r_hat, done, &y, logp, alpha_v, cfg.gamma));
        ImaginedValue { y_img, reward, penalty, done, q_last }
    }

    /// One iteration of Algorithm 1 (lines 7-12) on the minibatch `b` of dataset rows `idx`.
    #[allow(clippy::too_many_arguments)]
    pub fn update(
        &mut self,
        step: usize,
        b: &Batch,
        idx: &Tensor,
        behavior: &Behavior,
        dynamics: &Dynamics,
        healthy: Option<Healthy>,
        rng: &mut TrainRng,
    ) -> Stats {
        self.schedule(step);
        let alpha = self.alpha();
        let Targets { y_in, s_ood, a_oos, computed, img: ImaginedValue { y_img, .. }, y_lmt, y_ood, outside, floor_lifts, .. } =
            self.targets(b, idx, behavior, dynamics, healthy, self.precision, TargetRows::Taken, rng);
        let (cfg, ac) = (&self.cfg, &mut self.ac);
        // Eq. 11, over the OOD rows that take their target.
        let q_in = q(&ac.critic, &b.obs, &b.act);
        let q_ood = q(&ac.critic, &rows_of(computed.as_ref(), &s_ood), &rows_of(computed.as_ref(), &a_oos));
        let critic_loss = critic_loss(&q_in, &y_in, &q_ood, &y_ood, s_ood.size()[0], cfg.eta, cfg.ood_hinge);
        ac.critic_opt.backward_step(&critic_loss);
        // Eq. 16.
        let (actor_loss, logp) = ac.actor_step(&b.obs, &alpha, rng);
        if cfg.entropy {
            ac.alpha_step(&logp, cfg.target_entropy.unwrap_or(-(ac.act_dim as f64)));
        }
        ac.soft_update(cfg.tau);
        let gap = &y_img - &y_lmt;
        // No row may take the OOD target (all within the radius): its statistics are then NaN.
        let extreme = |f: fn(&Tensor) -> Tensor| if gap.numel() == 0 { Tensor::from(f32::NAN) } else { f(&gap) };
        // The targets' means and which side of Eq. 13's min binds (the paper's appendix figure
        // plots the gap y_img - y_lmt over the batch), over the OOD rows that take the target.
        let mut stats = vec![
            ("critic_loss", critic_loss.detach()),
            ("actor_loss", actor_loss),
            ("q_in", q_in.detach().mean(Kind::Float)),
            ("q_ood", q_ood.detach().mean(Kind::Float)),
            ("y_in", y_in.mean(Kind::Float)),
            ("y_ood", y_ood.mean(Kind::Float)),
            ("y_img", y_img.mean(Kind::Float)),
            ("y_lmt", y_lmt.mean(Kind::Float)),
            ("img_binds", img_binds(&y_img, &y_lmt).mean(Kind::Float)),
            ("gap_min", extreme(Tensor::min)),
            ("gap_max", extreme(Tensor::max)),
            ("alpha", alpha.view([])),
        ];
        // Only runs that leave in-support actions out log the share left in (a run's columns
        // stay the same across its resumes).
        if let Some(outside) = outside {
            stats.push(("ood_outside", outside.mean(Kind::Float)));
        }
        if let Some(lifts) = floor_lifts {
            stats.push(("floor_lifts", lifts.mean(Kind::Float)));
        }
        // With the hinge, the share of OOD errors it keeps (values above their target), over
        // every critic and OOD row that takes the target.
        if cfg.ood_hinge {
            stats.push(("ood_above", q_ood.detach().gt_tensor(&y_ood.unsqueeze(0)).to_kind(Kind::Float).mean(Kind::Float)));
        }
        stats
    }
}

/// ILQ with its frozen pre-trained parts, as `ilq train` runs it: the dynamics ensemble and the
/// behavior actions; `healthy` is the env's.
pub struct IlqLearner {
    pub ilq: Ilq,
    pub dynamics: Dynamics,
    pub behavior: Behavior,
    pub healthy: Option<Healthy>,
}

impl Learner for IlqLearner {
    fn update(&mut self, step: usize, b: &Batch, idx: &Tensor, rng: &mut TrainRng) -> Stats {
        self.ilq.update(step, b, idx, &self.behavior, &self.dynamics, self.healthy, rng)
    }

    fn actor_layers(&self) -> Vec<(Tensor, Tensor)> {
        self.ilq.ac.actor.net.layers()
    }

    fn state_tensors(&self) -> Vec<(String, Tensor)> {
        self.ilq.ac.state_tensors()
    }

    fn optimizer_steps(&self) -> Vec<i64> {
        self.ilq.ac.optimizer_steps().to_vec()
    }

    fn load_state(&mut self, t: &Tensors, steps: &[i64]) -> Result<(), CheckpointError> {
        self.ilq.ac.load_state(t, steps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(v: &[f32]) -> Tensor {
        Tensor::from_slice(v)
    }

    fn close(a: &Tensor, b: &[f32]) {
        let a = Vec::<f32>::try_from(a.reshape([-1])).unwrap();
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < 1e-5, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn bellman_target_by_hand() {
        // r + 0.99 (1 - d) (q - 0.2 logp): [1 + 0.99 (5 - 0.2 * -1), 2 + 0, -1 + 0.99 (0.5 - 0.2 * 0.5)]
        let y = bellman_target(&t(&[1.0, 2.0, -1.0]), &t(&[0.0, 1.0, 0.0]), &t(&[5.0, 7.0, 0.5]), &t(&[-1.0, 3.0, 0.5]), 0.2, 0.99);
        close(&y, &[1.0 + 0.99 * 5.2, 2.0, -1.0 + 0.99 * 0.4]);
    }

    /// Without this test, imagined falls were bootstrapped from the critics' extrapolation at
    /// fallen states, where the critics are never trained.
    #[test]
    fn imagined_falls_are_terminal_as_the_env_says() {
        use ilq_sim::EnvKind;
        // Hopper observations [z, angle, 9 more]: healthy; too low; tilted; a joint at 150; NaN.
        let mut rows = [[1.2, 0.05, 0.0]; 5];
        rows[1][0] = 0.6;
        rows[2][1] = -0.3;
        rows[3][2] = 150.0;
        rows[4][2] = f64::NAN;
        let hopper: Vec<f32> = rows.iter().flat_map(|r| [r[0], r[1], r[2], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).map(|v| v as f32).collect();
        let obs = t(&hopper).view([5, 11]);
        close(&imagined_terminal(EnvKind::Hopper.healthy(), &obs), &[0.0, 1.0, 1.0, 1.0, 1.0]);
        // Walker2d bounds z in (0.8, 2) and the angle in (-1, 1), nothing else.
        let walker = t(&[1.2, 0.5, 150.0, 2.1, 0.0, 0.0, 1.0, -1.5, 0.0]).view([3, 3]);
        close(&imagined_terminal(EnvKind::Walker2d.healthy(), &walker), &[0.0, 1.0, 1.0]);
        close(&imagined_terminal(EnvKind::HalfCheetah.healthy(), &walker), &[0.0, 0.0, 0.0]);
        // Eq. 14 with it: a terminal imagined step keeps only the reward.
        let y = bellman_target(&t(&[3.0, 3.0]), &t(&[0.0, 1.0]), &t(&[100.0, 100.0]), &t(&[0.0, 0.0]), 0.2, 0.99);
        close(&y, &[102.0, 3.0]);
    }

    #[test]
    fn limitation_is_the_smaller_critics_best_behavior_action() {
        // [2 critics, 2 states, 3 samples]
        let qb = t(&[1.0, 4.0, 2.0, -1.0, -3.0, 0.0, 3.0, 2.0, 5.0, -2.0, 1.0, -5.0]).reshape([2, 2, 3]);
        // max over samples: critic 0 [4, 0], critic 1 [5, 1]; min over critics: [4, 0]
        close(&limitation_value(&qb), &[4.0, 0.0]);
    }

    #[test]
    fn the_imagined_side_binds_where_it_is_strictly_smaller() {
        close(&img_binds(&t(&[1.0, 2.0, 3.0, -1.0]), &t(&[2.0, 2.0, 1.0, 0.0])), &[1.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn ood_target_and_its_ablations_change_exactly_the_ood_target() {
        let (img, lmt) = (t(&[3.0, -1.0, 2.0]), t(&[1.0, 0.5, 2.0]));
        close(&ood_target(&img, &lmt, 0.5, OodTarget::ImaginationLimited), &[1.5, -0.5, 2.5]);
        close(&ood_target(&img, &lmt, 0.5, OodTarget::LimitationOnly), &[1.5, 1.0, 2.5]);
        close(&ood_target(&img, &lmt, 0.5, OodTarget::ImaginationOnly), &[3.5, -0.5, 2.5]);
        close(&ood_target(&img, &lmt, -2.0, OodTarget::ImaginationLimited), &[-1.0, -3.0, 0.0]);
    }

    #[test]
    fn eta_weights_the_two_squared_errors() {
        // Critic j, state i: in-sample error e_in, OOD error e_ood.
        let q_in = t(&[1.0, 2.0, 3.0, 4.0]).reshape([2, 2]);
        let y_in = t(&[0.0, 0.0]);
        let q_ood = t(&[0.0, 1.0, 1.0, 0.0]).reshape([2, 2]);
        let y_ood = t(&[1.0, 1.0]);
        // critic 0: in (1 + 4) / 2 = 2.5, ood (1 + 0) / 2 = 0.5; critic 1: in (9 + 16) / 2 = 12.5, ood 0.5
        let l = critic_loss(&q_in, &y_in, &q_ood, &y_ood, 2, 0.8, false);
        close(&l, &[0.8 * (2.5 + 12.5) + 0.2 * (0.5 + 0.5)]);
        close(&critic_loss(&q_in, &y_in, &q_ood, &y_ood, 2, 1.0, false), &[15.0]);
        // Row 0 left out of the OOD term (only row 1 given, of 2): critic 0's OOD error
        // (1 + 0) / 2 becomes (0 + 0) / 2, critic 1's (0 + 1) / 2 stays.
        let row1 = |t: &Tensor| t.narrow(-1, 1, 1);
        close(&critic_loss(&q_in, &y_in, &row1(&q_ood), &row1(&y_ood), 2, 0.8, false), &[0.8 * 15.0 + 0.2 * (0.0 + 0.5)]);
        // The hinge: every OOD value here is at or below its target of 1, so no OOD error is
        // left; against a target of 0 the errors are 0 or +1, all counted.
        close(&critic_loss(&q_in, &y_in, &q_ood, &y_ood, 2, 0.8, true), &[0.8 * 15.0]);
        let y_low = t(&[0.0, 0.0]);
        let both_ways = critic_loss(&q_in, &y_in, &q_ood, &y_low, 2, 0.8, false);
        close(&critic_loss(&q_in, &y_in, &q_ood, &y_low, 2, 0.8, true), &[both_ways.double_value(&[]) as f32]);
        // Mixed signs: critic 0 errors (-0.5, +0.5), critic 1 (+0.5, -0.5): half of each counts.
        let y_mid = t(&[0.5, 0.5]);
        close(&critic_loss(&q_in, &y_in, &q_ood, &y_mid, 2, 0.8, true), &[0.8 * 15.0 + 0.2 * (0.125 + 0.125)]);
    }

    /// A policy action is outside the support when every behavior sample of its state differs
    /// from it by more than the radius in some dimension.
    #[test]
    fn outside_support_is_farther_than_the_radius_from_every_behavior_sample() {
        // 2 rows, 2 samples each, 2 dimensions.
        let a = t(&[0.0, 0.0, 0.5, 0.5]).reshape([2, 2]);
        let behavior = t(&[0.05, -0.05, 0.9, 0.9, 0.0, 0.0, 0.5, 0.8]).reshape([2, 2, 2]);
        // Row 0: nearest sample 0.05 away (in); row 1: nearest 0.3 away in its second dimension (out).
        close(&outside_support(&a, &behavior, 0.1), &[0.0, 1.0]);
        close(&outside_support(&a, &behavior, 0.3 + 1e-6), &[0.0, 0.0]);
        assert!(from_toml("ood_support_radius = 0.0").unwrap_err().contains("ood_support_radius = 0"));
        assert_eq!(from_toml("ood_support_radius = 0.1").unwrap().ood_support_radius, Some(0.1));
        assert_eq!(from_toml("").unwrap().ood_support_radius, None, "the paper's practice by default");
    }

    fn from_toml(text: &str) -> Result<IlqConfig, String> {
        match crate::algos::algo::AlgoConfig::from_toml(crate::algos::algo::Algo::Ilq, text)? {
            crate::algos::algo::AlgoConfig::Ilq(c) => Ok(c),
            _ => unreachable!("parsed as ILQ"),
        }
    }

    #[test]
    fn bad_config_values_are_refused() {
        let e = from_toml("eta = 1.5").unwrap_err();
        assert!(e.contains("eta = 1.5: expected a value in [0, 1]"), "{e}");
        let e = from_toml("m_samples = 0").unwrap_err();
        assert!(e.contains("m_samples = 0"), "{e}");
        let e = from_toml("etaa = 0.5").unwrap_err();
        assert!(e.contains("unknown field `etaa`"), "{e}");
        let c = from_toml("eta = 0.95\ndelta = -2\nreward_penalty = 2.0\n[dynamics]\nmax_epochs = 40").unwrap();
        assert_eq!((c.eta, c.delta, c.reward_penalty, c.m_samples), (0.95, -2.0, 2.0, 10));
    }

    #[test]
    fn every_paper_config_parses() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() || path.file_stem().unwrap() == "quickstart" {
                continue;
            }
            let cfg = from_toml(&std::fs::read_to_string(&path).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let task = path.file_stem().unwrap().to_str().unwrap();
            assert!(ilq_sim::score::ref_returns(task).is_ok(), "{task} is a D4RL task");
            assert!(cfg.eta > 0.0);
            if task.starts_with("maze2d-") {
                // The paper's Maze2D table: eta 0.95 everywhere, delta -0.5 on umaze, 0 elsewhere.
                assert_eq!((cfg.eta, cfg.delta), (0.95, if task == "maze2d-umaze" { -0.5 } else { 0.0 }), "{task}");
            }
            n += 1;
        }
        assert_eq!(n, 18, "the paper's 12 MuJoCo and 6 Maze2D tasks");
        let layered = |layers: &[std::path::PathBuf]| match crate::algos::algo::AlgoConfig::read_layers(crate::algos::algo::Algo::Ilq, layers)
            .unwrap_or_else(|e| panic!("{e:#}"))
        {
            crate::algos::algo::AlgoConfig::Ilq(c) => c,
            other => panic!("{other:?}"),
        };
        // tools/ilq-diagnosis layers a row on a task's config (`--config TASK --config ROW`).
        for entry in std::fs::read_dir(dir.join("diagnosis")).unwrap() {
            let path = entry.unwrap().path();
            let row: toml::Table = toml::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            let cfg = layered(&[dir.join("hopper-medium.toml"), path.clone()]);
            let delta = row.get("delta").and_then(|v| v.as_float()).unwrap_or(-2.0);
            assert_eq!(cfg.delta, delta, "{}: the task's values stay unless the row sets them", path.display());
            if let Some(eta) = row.get("eta").and_then(|v| v.as_float()) {
                assert_eq!(cfg.eta, eta, "{}: the row's value replaces the task's", path.display());
            }
        }
        // The experiment grid's layers (trainer/configs/grid/README.md): f32 targets and the OOD
        // support radius 0.3 everywhere, eta capped at 0.5 on the locomotion tasks; nothing else.
        let mut grid = 0;
        for entry in std::fs::read_dir(dir.join("grid")).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_none_or(|e| e != "toml") {
                continue;
            }
            let task = path.file_stem().unwrap().to_str().unwrap();
            let paper = layered(&[dir.join(format!("{task}.toml"))]);
            let with_grid = layered(&[dir.join(format!("{task}.toml")), path.clone()]);
            let eta = if task.starts_with("maze2d-") { paper.eta } else { paper.eta.min(0.5) };
            assert_eq!(IlqConfig { eta, frozen_precision: FrozenPrecision::F32, ood_support_radius: Some(0.3), ..paper }, with_grid, "{}", path.display());
            grid += 1;
        }
        assert!(grid >= 4, "a layer for each task of the grid");
    }

    /// Stored samples serve an OOD state s' from the row that holds it; an s' that no row holds
    /// takes another row's samples and is left out of the OOD term.
    #[test]
    fn stored_samples_at_next_states_are_the_successor_rows() {
        // 4 rows of 4 samples (the targets' m_samples), row r's 4r..4r + 3.
        let samples = Tensor::arange(16, (Kind::Float, Device::Cpu)).view([4, 4, 1]);
        let behavior = Behavior::Stored { samples, successor: Tensor::from_slice(&[1i64, 2, -1, -1]) };
        let mut rng = TrainRng::new(0);
        let b = Batch {
            obs: rng.normal(&[2, 3], Device::Cpu),
            act: rng.normal(&[2, 1], Device::Cpu),
            rew: rng.normal(&[2], Device::Cpu),
            next_obs: rng.normal(&[2, 3], Device::Cpu),
            done: Tensor::zeros([2], (Kind::Float, Device::Cpu)),
        };
        let idx = Tensor::from_slice(&[0i64, 2]);
        let (at, known) = behavior.actions(&ood_states(&b, true), &idx, true, 4, &mut rng);
        // Rows 0 and 2 at s; at s' row 0's successor 1, and row 2's none (row 0's, left out).
        let rows = |r: &[f32]| r.iter().flat_map(|&r| (0..4).map(move |j| 4.0 * r + j as f32)).collect::<Vec<f32>>();
        close(&at, &rows(&[0.0, 2.0, 1.0, 0.0]));
        close(&known.unwrap(), &[1.0, 1.0, 1.0, 0.0]);
        let (at, known) = behavior.actions(&ood_states(&b, false), &idx, false, 4, &mut rng);
        close(&at, &rows(&[0.0, 2.0]));
        assert!(known.is_none());
        // Through the targets, with 2 OOD actions per state: the left-out state's two rows.
        let inputs = TargetInputs { b, idx, behavior, dynamics: tiny_dynamics(3, 1) };
        let ood_rows = |cfg: IlqConfig| inputs.targets(IlqConfig { ood_next_states: true, ood_actions: 2, ..cfg }, None).ood_rows;
        close(&ood_rows(IlqConfig::default()).unwrap(), &[1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
        // With the radius, a row takes the target where it is outside the support and held.
        let t = inputs.targets(IlqConfig { ood_next_states: true, ood_actions: 2, ood_support_radius: Some(0.5), ..Default::default() }, None);
        let want = t.outside.unwrap() * Tensor::from_slice(&[1.0f32, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0]);
        close(&t.ood_rows.unwrap(), &Vec::<f32>::try_from(want).unwrap());
        assert!(from_toml("ood_actions = 0").unwrap_err().contains("ood_actions = 0"));
        assert!(from_toml("ood_next_states = true").unwrap().ood_next_states, "stored samples serve s'");
    }

    fn tiny_dynamics(o: i64, a: i64) -> Dynamics {
        Dynamics::new(DynamicsConfig { members: 3, elites: 2, hidden: 8, hidden_layers: 1, ..Default::default() }, o, a, Device::Cpu)
    }

    /// What `Ilq::targets` reads: a batch of random transitions from these observations (the
    /// successors drawn at random unless given), 4 stored behavior samples per row and a tiny
    /// dynamics ensemble.
    struct TargetInputs {
        b: Batch,
        idx: Tensor,
        behavior: Behavior,
        dynamics: Dynamics,
    }

    impl TargetInputs {
        fn new(obs: Tensor, next_obs: Option<Tensor>, a: i64, rng: &mut TrainRng) -> TargetInputs {
            let (n, o) = (obs.size()[0], obs.size()[1]);
            let act = rng.uniform(&[n, a], -1.0, 1.0, Device::Cpu);
            let rew = rng.normal(&[n], Device::Cpu);
            let next_obs = next_obs.unwrap_or_else(|| rng.normal(&[n, o], Device::Cpu));
            let b = Batch { obs, act, rew, next_obs, done: Tensor::zeros([n], (Kind::Float, Device::Cpu)) };
            let behavior =
                Behavior::Stored { samples: rng.uniform(&[n, 4, a], -1.0, 1.0, Device::Cpu), successor: Tensor::full([n], -1, (Kind::Int64, Device::Cpu)) };
            TargetInputs { b, idx: Tensor::arange(n, (Kind::Int64, Device::Cpu)), behavior, dynamics: tiny_dynamics(o, a) }
        }

        /// The targets of a fresh 16-unit ILQ with `cfg`'s other fields, the same draws each call.
        fn targets(&self, cfg: IlqConfig, healthy: Option<Healthy>) -> Targets {
            self.targets_of(cfg, healthy, TargetRows::All)
        }

        fn targets_of(&self, cfg: IlqConfig, healthy: Option<Healthy>, which: TargetRows) -> Targets {
            let (o, a) = (self.b.obs.size()[1], self.b.act.size()[1]);
            tch::manual_seed(0);
            let ilq = Ilq::new(IlqConfig { hidden: vec![16], m_samples: 4, ..cfg }, o, a, Device::Cpu);
            ilq.targets(&self.b, &self.idx, &self.behavior, &self.dynamics, healthy, Precision::F32, which, &mut TrainRng::new(7))
        }
    }

    /// With `behavior-floor` the in-sample target bootstraps from Eq. 15 at s' where that is
    /// above the policy's value there, and is Eq. 12's everywhere else: rows whose s' no row
    /// holds, rows it does not lift, terminal rows.
    #[test]
    fn the_behavior_floor_lifts_the_in_sample_bootstrap_to_eq15_at_s_prime() {
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let mut rng = TrainRng::new(5);
        let mut inputs = TargetInputs::new(rng.normal(&[32, 3], Device::Cpu), None, 2, &mut rng);
        // Row i's next state is row i + 1's state, but for every fourth row (a timeout's s').
        let successor: Vec<i64> = (0..32).map(|i| if i % 4 == 3 { -1 } else { i + 1 }).collect();
        let samples = rng.uniform(&[33, 4, 2], -1.0, 1.0, Device::Cpu);
        inputs.b.next_obs = Tensor::cat(&[inputs.b.obs.narrow(0, 1, 31), rng.normal(&[1, 3], Device::Cpu)], 0);
        inputs.b.done = Tensor::from_slice(&(0..32).map(|i| f32::from(i == 5)).collect::<Vec<_>>());
        inputs.behavior = Behavior::Stored { samples: samples.shallow_clone(), successor: Tensor::from_slice(&successor) };
        // Without the entropy term, so that y_in = r + gamma (1 - d) V(s') by hand.
        let cfg = IlqConfig { entropy: false, ..Default::default() };
        let policy = inputs.targets(cfg.clone(), None);
        let floor = inputs.targets(IlqConfig { in_sample_bootstrap: InSampleBootstrap::BehaviorFloor, ..cfg.clone() }, None);
        assert!(policy.floor_lifts.is_none());
        let lifts = Vec::<f32>::try_from(floor.floor_lifts.unwrap()).unwrap();
        // Eq. 15 at s' by hand, from the same critics (the helper seeds them alike).
        tch::manual_seed(0);
        let ilq = Ilq::new(IlqConfig { hidden: vec![16], m_samples: 4, ..cfg }, 3, 2, Device::Cpu);
        let at_next = samples.index_select(0, &Tensor::from_slice(&successor).clamp_min(0));
        let lmt = tch::no_grad(|| limitation_value(&q(&ilq.ac.target.net, &inputs.b.next_obs.unsqueeze(1).expand([32, 4, -1], false), &at_next)));
        let [y_pol, y_flo, rew, lmt] = [&policy.y_in, &floor.y_in, &inputs.b.rew, &lmt].map(|t| Vec::<f32>::try_from(t.shallow_clone()).unwrap());
        let v_policy = |i: usize| (y_pol[i] - rew[i]) / 0.99;
        for i in 0..32 {
            let lifted = lifts[i] == 1.0;
            if successor[i] < 0 {
                assert!(!lifted, "row {i}: its s' has no samples");
            } else if i != 5 {
                assert_eq!(lifted, lmt[i] > v_policy(i), "row {i}: lifted exactly where Eq. 15 at s' is above the policy's value");
            }
            let want = if i == 5 {
                rew[i]
            } else if lifted {
                rew[i] + 0.99 * lmt[i]
            } else {
                y_pol[i]
            };
            assert!((y_flo[i] - want).abs() < 1e-4, "row {i}: {} against {want}", y_flo[i]);
        }
        let n_lifted = lifts.iter().filter(|&&l| l == 1.0).count();
        assert!(n_lifted > 0 && n_lifted < 24, "lifted rows and rows left: {n_lifted} of 24 with samples");
        assert_eq!(from_toml("in_sample_bootstrap = \"behavior-floor\"").unwrap().in_sample_bootstrap, InSampleBootstrap::BehaviorFloor);
        assert!(from_toml("in_sample_bootstrap = \"floor\"").is_err());
    }

    /// The update computes the imagined and limitation values of the OOD rows that take their
    /// target only: they are those the computation on every row gives them, from the same draws
    /// (several OOD actions per state, several imagined steps, sampled and mean successors), and
    /// the critic loss over them is the one over every row with the others left out.
    #[test]
    fn the_update_computes_only_the_ood_rows_that_take_their_target() {
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let mut rng = TrainRng::new(3);
        let inputs = TargetInputs::new(rng.normal(&[32, 3], Device::Cpu), None, 2, &mut rng);
        for (ood_actions, imagination_steps, imagined_successor) in
            [(1, 1, ImaginedSuccessor::Sampled), (3, 2, ImaginedSuccessor::Sampled), (2, 1, ImaginedSuccessor::Mean)]
        {
            let cfg =
                IlqConfig { ood_actions, imagination_steps, imagined_successor, ood_support_radius: Some(0.6), reward_penalty: 1.0, ..Default::default() };
            let all = inputs.targets_of(cfg.clone(), None, TargetRows::All);
            let taken = inputs.targets_of(cfg, None, TargetRows::Taken);
            assert!(all.computed.is_none());
            let rows = taken.computed.as_ref().expect("a radius leaves rows out");
            let mask = all.ood_rows.as_ref().unwrap();
            let total = mask.size()[0];
            let n = rows.rows.size()[0];
            assert_eq!(n, mask.sum(Kind::Float).double_value(&[]) as i64);
            assert!(0 < n && n < total, "rows on both sides of the radius: {n} of {total}");
            for (name, a, b) in [
                ("y_img", &all.img.y_img, &taken.img.y_img),
                ("y_lmt", &all.y_lmt, &taken.y_lmt),
                ("y_ood", &all.y_ood, &taken.y_ood),
                ("penalty", &all.img.penalty, &taken.img.penalty),
            ] {
                assert_eq!(b.size(), [n], "{name}");
                let diff = (rows.select(a) - b).abs().max().double_value(&[]);
                assert!(diff < 1e-4, "{name} differs by {diff} (ood_actions {ood_actions})");
            }
            let q_ood = rng.normal(&[2, total], Device::Cpu);
            let (q_in, y_in) = (rng.normal(&[2, 32], Device::Cpu), rng.normal(&[32], Device::Cpu));
            let left_out = ((&q_ood - all.y_ood.unsqueeze(0)) * mask.unsqueeze(0)).square().sum(Kind::Float) / total as f64;
            let want = twin_mse(&q_in, &y_in) * 0.7 + left_out * 0.3;
            let got = critic_loss(&q_in, &y_in, &q_ood.index_select(1, &rows.rows), &taken.y_ood, total, 0.7, false);
            assert!((got - want).abs().double_value(&[]) < 1e-4);
        }
    }

    /// Without the entropy backup the targets are those of a run without entropy (alpha 0 in
    /// Eqs. 12 and 14), while the actor keeps its entropy term.
    #[test]
    fn without_the_entropy_backup_the_targets_drop_alpha_log_pi() {
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let mut rng = TrainRng::new(1);
        let inputs = TargetInputs::new(rng.normal(&[16, 3], Device::Cpu), None, 2, &mut rng);
        let y_in = |entropy: bool, entropy_backup: bool| inputs.targets(IlqConfig { entropy, entropy_backup, ..Default::default() }, None).y_in;
        let (soft, hard, none) = (y_in(true, true), y_in(true, false), y_in(false, true));
        assert_eq!((&hard - &none).abs().max().double_value(&[]), 0.0);
        assert!((&soft - &hard).abs().max().double_value(&[]) > 1e-3, "alpha = 1 at the start: the soft backup differs");
    }

    /// With several imagined steps, a first step that falls keeps only its reward (the later
    /// steps, taken from a fallen state, count for nothing); where nothing falls they count.
    #[test]
    fn a_fall_ends_the_imagined_rollout() {
        use ilq_sim::EnvKind;
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let mut rng = TrainRng::new(1);
        // Torso height -10: every imagined successor fails hopper's healthy test (z > 0.7).
        let obs = rng.normal(&[16, 11], Device::Cpu).index_fill(1, &Tensor::from_slice(&[0i64]), -10.0);
        let inputs = TargetInputs::new(obs.shallow_clone(), Some(obs), 3, &mut rng);
        let y_img =
            |imagination_steps: usize, healthy: Option<Healthy>| inputs.targets(IlqConfig { imagination_steps, ..Default::default() }, healthy).img.y_img;
        let hopper = EnvKind::Hopper.healthy();
        assert_eq!((y_img(3, hopper) - y_img(1, hopper)).abs().max().double_value(&[]), 0.0);
        assert!((y_img(3, None) - y_img(1, None)).abs().max().double_value(&[]) > 1e-3);
        assert!(from_toml("imagination_steps = 0").unwrap_err().contains("imagination_steps = 0"));
        assert_eq!(from_toml("imagined_successor = \"mean\"").unwrap().imagined_successor, ImaginedSuccessor::Mean);
        assert_eq!(from_toml("").unwrap().imagined_successor, ImaginedSuccessor::Sampled, "MOPO's practice by default");
    }

    /// The parts the targets report make y_img, row by row (one imagined step, no entropy
    /// backup: y_img = r - penalty + gamma (1 - fell) Q(last)); with the penalty weight 0 the
    /// penalty is 0; without a healthy test nothing falls, and with hopper's on states below its
    /// healthy height everything does; the same with the elite's mean as the successor.
    #[test]
    fn the_imagined_parts_add_up_to_y_img() {
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let mut rng = TrainRng::new(2);
        // Torso height -10: every imagined successor fails hopper's healthy test (z > 0.7).
        let obs = rng.normal(&[16, 11], Device::Cpu).index_fill(1, &Tensor::from_slice(&[0i64]), -10.0);
        let inputs = TargetInputs::new(obs, None, 3, &mut rng);
        let hopper = ilq_sim::EnvKind::Hopper.healthy();
        let (sampled, mean) = (ImaginedSuccessor::Sampled, ImaginedSuccessor::Mean);
        for (reward_penalty, healthy, fell, imagined_successor) in
            [(1.5, None, 0.0, sampled), (0.0, None, 0.0, sampled), (1.5, hopper, 1.0, sampled), (1.5, None, 0.0, mean)]
        {
            let t = inputs.targets(IlqConfig { reward_penalty, entropy_backup: false, imagined_successor, ..Default::default() }, healthy);
            let img = &t.img;
            let kept = img.done.ones_like() - &img.done;
            let parts: Tensor = &img.reward - &img.penalty + kept * &img.q_last * 0.99;
            assert!((&img.y_img - parts).abs().max().double_value(&[]) < 1e-4);
            assert_eq!(img.penalty.abs().max().double_value(&[]) == 0.0, reward_penalty == 0.0);
            assert_eq!(img.done.mean(Kind::Float).double_value(&[]), fell);
        }
    }

    /// MCQ's choices (several OOD actions at s and s', fresh or stored behavior samples) and
    /// the stored default all train; the binding fraction is a fraction.
    #[test]
    fn updates_run_on_a_tiny_batch() {
        for (k, next, fresh, hinge) in [(1, false, false, false), (3, true, true, false), (2, false, true, true), (2, true, false, true)] {
            updates_run(k, next, fresh, hinge);
        }
    }

    fn updates_run(ood_actions: usize, ood_next_states: bool, fresh: bool, ood_hinge: bool) {
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let (o, a, n, m) = (3, 2, 32, 4);
        let behavior_samples = if fresh { BehaviorSamples::Fresh } else { BehaviorSamples::Stored };
        let cfg = IlqConfig { hidden: vec![16, 16], m_samples: m, ood_actions, ood_next_states, behavior_samples, ood_hinge, ..Default::default() };
        cfg.validate().unwrap();
        let mut ilq = Ilq::new(cfg, o, a, Device::Cpu);
        let dynamics = tiny_dynamics(o, a);
        let mut rng = TrainRng::new(0);
        let b = Batch {
            obs: rng.normal(&[n, o], Device::Cpu),
            act: rng.uniform(&[n, a], -1.0, 1.0, Device::Cpu),
            rew: rng.normal(&[n], Device::Cpu),
            next_obs: rng.normal(&[n, o], Device::Cpu),
            done: Tensor::zeros([n], (Kind::Float, Device::Cpu)),
        };
        let behavior = if fresh {
            Behavior::Fresh(Box::new(DiffusionBehavior::new(DiffusionConfig { hidden: 8, ..Default::default() }, o, a, Device::Cpu)))
        } else {
            let successor = Tensor::arange_start(1, n + 1, (Kind::Int64, Device::Cpu)).clamp_max(n - 1);
            Behavior::Stored { samples: rng.uniform(&[n, m as i64, a], -1.0, 1.0, Device::Cpu), successor }
        };
        let idx = Tensor::arange(n, (Kind::Int64, Device::Cpu));
        let before = ilq.ac.critic_vars()[0].1.copy();
        for step in 0..5 {
            let stats = ilq.update(step, &b, &idx, &behavior, &dynamics, None, &mut rng);
            let get = |name: &str| stats.iter().find(|(n, _)| *n == name).map(|(_, t)| t.double_value(&[]));
            let s = |name: &str| get(name).unwrap_or_else(|| panic!("no {name} logged"));
            assert!(["critic_loss", "actor_loss", "y_in", "y_ood"].iter().all(|n| s(n).is_finite()));
            // Only a run with the hinge logs the share of OOD errors it keeps.
            assert_eq!(get("ood_above").is_some(), ood_hinge);
            assert!(get("ood_above").is_none_or(|share| (0.0..=1.0).contains(&share)));
            assert!(s("gap_min") <= s("gap_max"));
            assert!((0.0..=1.0).contains(&s("img_binds")));
        }
        let after = &ilq.ac.critic_vars()[0].1;
        assert!((after - before).abs().max().double_value(&[]) > 0.0, "the critics learn");
        assert_eq!(ilq.ac.optimizer_steps(), [5, 5, 5]);
    }
}
