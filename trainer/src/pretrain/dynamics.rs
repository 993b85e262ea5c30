//! The dynamics model ILQ imagines with (ILQ paper Eq. 6): MOPO's ensemble of Gaussian MLPs
//! (Yu et al. 2020) over standardised [s, a], predicting [r, s' - s] with a learned, softly
//! bounded log-variance; trained by maximum likelihood with a holdout set, early stopping and
//! elites, and queried with MOPO's optional uncertainty penalty on the reward.

use anyhow::Context;
use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::algos::nets::{Activation, Mlp};
use crate::algos::optim::Adam;
use crate::checkpoint::{self, CheckpointError, Tensors};
use crate::data::dataset::Transitions;
use crate::rng::{Subset, TrainRng, rows_of};

/// Every hyperparameter of the dynamics ensemble, with MOPO's values.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DynamicsConfig {
    /// Ensemble members (7).
    pub members: i64,
    /// Members used for prediction, those with the lowest holdout MSE (5).
    pub elites: usize,
    /// Hidden width of each member (200), swish activations.
    pub hidden: i64,
    /// Hidden layers of each member (4).
    pub hidden_layers: usize,
    /// L2 weight decay per layer, input to output (2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4).
    pub weight_decay: Vec<f64>,
    /// Adam learning rate (1e-3).
    pub lr: f64,
    /// Minibatch size of each member (256).
    pub batch_size: usize,
    /// Holdout: this fraction of the data (0.2), at most `max_holdout` samples.
    pub holdout_ratio: f64,
    /// The holdout's size cap (1000).
    pub max_holdout: usize,
    /// Epoch budget (40, ILQ paper).
    pub max_epochs: usize,
    /// Early stopping after this many epochs in a row in which no member improved its holdout
    /// MSE by more than `min_improvement` (5).
    pub patience: usize,
    /// The relative holdout improvement that counts (1%).
    pub min_improvement: f64,
    /// Initial upper bound of the predicted log-variance (0.5; learnt, penalised).
    pub max_logvar_init: f64,
    /// Initial lower bound of the predicted log-variance (-10; learnt, penalised).
    pub min_logvar_init: f64,
    /// Weight of the log-variance bounds' penalty in the loss (0.01).
    pub logvar_bound_coef: f64,
}

impl Default for DynamicsConfig {
    fn default() -> Self {
        DynamicsConfig {
            members: 7,
            elites: 5,
            hidden: 200,
            hidden_layers: 4,
            weight_decay: vec![2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4],
            lr: 1e-3,
            batch_size: 256,
            holdout_ratio: 0.2,
            max_holdout: 1000,
            max_epochs: 40,
            patience: 5,
            min_improvement: 0.01,
            max_logvar_init: 0.5,
            min_logvar_init: -10.0,
            logvar_bound_coef: 0.01,
        }
    }
}

/// How training went.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DynamicsReport {
    pub epochs: usize,
    /// Holdout MSE of each member's mean prediction, at its best epoch.
    pub holdout_mse: Vec<f64>,
    pub elites: Vec<i64>,
    /// The stage's training time over all the processes that took part in it; `None` when a
    /// process resumed a checkpoint written before the time was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall_seconds: Option<f64>,
}

/// Where [`Dynamics::train`] checkpoints after each epoch (`dynamics-partial.*` in `dir`), and
/// the key a checkpoint must carry to be continued from.
pub struct EpochCheckpoint {
    pub dir: std::path::PathBuf,
    pub key: serde_json::Value,
}

#[derive(Serialize, Deserialize)]
struct EpochState {
    key: serde_json::Value,
    epochs: usize,
    stale: usize,
    best: Vec<f64>,
    rng: crate::rng::RngState,
    optimizer_steps: i64,
    /// The speed since this process took up the stage, for `ilq progress`'s time left
    /// (checkpoints written before it was added lack it).
    #[serde(default)]
    seconds_per_epoch: Option<f64>,
    /// Training time of the epochs done (`None`: a checkpoint written before it was recorded).
    #[serde(default)]
    wall_seconds: Option<f64>,
}

/// Where a checkpointed dynamics stage is, for progress reports.
#[derive(Clone, Debug, PartialEq)]
pub struct EpochProgress {
    pub epochs: usize,
    /// Epochs in a row without improvement (early stopping at `patience`).
    pub stale: usize,
    pub seconds_per_epoch: Option<f64>,
}

impl EpochCheckpoint {
    fn path(&self) -> std::path::PathBuf {
        self.dir.join("dynamics-partial.safetensors")
    }

    /// The saved epoch, if there is one for this key.
    fn load(&self) -> anyhow::Result<Option<(Tensors, EpochState)>> {
        let path = self.path();
        match checkpoint::read_state::<EpochState>(&path)?.filter(|s| s.key == self.key) {
            Some(state) => Ok(Some((Tensors::load(&path)?, state))),
            None => Ok(None),
        }
    }

    fn save(&self, tensors: &[(String, Tensor)], state: &EpochState) -> anyhow::Result<()> {
        Ok(checkpoint::save_with_state(&self.path(), tensors, state)?)
    }

    /// Deletes the checkpoint (once the trained model is saved elsewhere).
    pub fn remove(&self) {
        let _ = std::fs::remove_file(self.path());
    }

    /// Where the checkpoint in `dir` is, whatever its key.
    pub fn saved_progress(dir: &std::path::Path) -> anyhow::Result<Option<EpochProgress>> {
        let c = EpochCheckpoint { dir: dir.to_path_buf(), key: serde_json::Value::Null };
        Ok(checkpoint::read_state::<EpochState>(&c.path())?.map(|s| EpochProgress { epochs: s.epochs, stale: s.stale, seconds_per_epoch: s.seconds_per_epoch }))
    }
}

/// One imagined step for a batch.
pub struct Imagined {
    pub reward: Tensor,
    pub next_obs: Tensor,
    /// MOPO's uncertainty: max over members of the norm of the predicted std.
    pub uncertainty: Tensor,
}

pub struct Dynamics {
    pub cfg: DynamicsConfig,
    vs: VarStore,
    net: Mlp,
    max_logvar: Tensor,
    min_logvar: Tensor,
    in_mean: Tensor,
    in_std: Tensor,
    obs_dim: i64,
    act_dim: i64,
    pub elites: Vec<i64>,
}

impl Dynamics {
    pub fn new(cfg: DynamicsConfig, obs_dim: i64, act_dim: i64, device: Device) -> Self {
        let vs = VarStore::new(device);
        let root = vs.root();
        let out = 1 + obs_dim;
        let mut sizes = vec![obs_dim + act_dim];
        sizes.extend(std::iter::repeat_n(cfg.hidden, cfg.hidden_layers));
        sizes.push(2 * out);
        let net = Mlp::new(&(&root / "net"), &sizes, Activation::Swish, Some(cfg.members));
        let max_logvar = root.var("max_logvar", &[out], tch::nn::Init::Const(cfg.max_logvar_init));
        let min_logvar = root.var("min_logvar", &[out], tch::nn::Init::Const(cfg.min_logvar_init));
        let in_mean = root.zeros_no_train("in_mean", &[obs_dim + act_dim]);
        let in_std = root.ones_no_train("in_std", &[obs_dim + act_dim]);
        let elites = (0..cfg.elites as i64).collect();
        Dynamics { cfg, vs, net, max_logvar, min_logvar, in_mean, in_std, obs_dim, act_dim, elites }
    }

    fn device(&self) -> Device {
        self.net.device()
    }

    /// Mean and bounded log-variance `[E, B, 1 + obs]` for standardised inputs.
    fn forward(&self, x: &Tensor) -> (Tensor, Tensor) {
        let out = self.net.forward(x);
        let n = 1 + self.obs_dim;
        let mean = out.narrow(-1, 0, n);
        let raw = out.narrow(-1, n, n);
        let logvar = &self.max_logvar - (&self.max_logvar - raw).softplus();
        let logvar = &self.min_logvar + (logvar - &self.min_logvar).softplus();
        (mean, logvar)
    }

    fn inputs(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        (Tensor::cat(&[obs, act], -1) - &self.in_mean) / &self.in_std
    }

    /// Gaussian negative log-likelihood (up to constants) of each member, summed, plus the
    /// log-variance bound penalty; `x` `[E, B, in]`, `y` `[E, B, out]`.
    fn loss(&self, x: &Tensor, y: &Tensor) -> Tensor {
        let (mean, logvar) = self.forward(x);
        let nll = ((mean - y).square() * (-&logvar).exp() + &logvar).mean_dim(&[1i64, 2][..], false, Kind::Float).sum(Kind::Float);
        nll + (self.max_logvar.sum(Kind::Float) - self.min_logvar.sum(Kind::Float)) * self.cfg.logvar_bound_coef
    }
    /// Adam over every parameter but the input scaler, each hidden layer's weights with its
    /// own weight decay (MOPO's).
    pub fn optimizer(&self) -> Adam {
        let params = checkpoint::named(&self.vs, "")
            .into_iter()
            .filter(|(name, _)| !name.starts_with("in_"))
            .map(|(name, t)| {
                let decay =
                    name.strip_prefix("net.w").and_then(|i| i.parse::<usize>().ok()).map_or(0.0, |i| self.cfg.weight_decay.get(i).copied().unwrap_or(0.0));
                (name, t, decay)
            })
            .collect();
        Adam::new(params, self.cfg.lr)
    }

    /// One epoch: each member's bootstrap rows `boot` `[E, m]` of the standardised inputs `x`
    /// and targets `y`, shuffled, in minibatches of `batch_size`. `stop`, asked before each
    /// minibatch, abandons the epoch (returns false): SIGTERM must not wait for the minutes an
    /// epoch of a large dataset takes.
    pub fn train_epoch(&self, opt: &mut Adam, x: &Tensor, y: &Tensor, boot: &Tensor, rng: &mut TrainRng, stop: impl Fn() -> bool) -> bool {
        let (e, m) = (boot.size()[0], boot.size()[1]);
        let bs = self.cfg.batch_size as i64;
        let idx = boot.index_select(1, &rng.permutation(m as usize, boot.device()));
        let mut start = 0;
        while start < m {
            if stop() {
                return false;
            }
            let len = bs.min(m - start);
            let b = idx.narrow(1, start, len).reshape([-1]);
            let loss = self.loss(&x.index_select(0, &b).view([e, len, -1]), &y.index_select(0, &b).view([e, len, -1]));
            opt.backward_step(&loss);
            start += len;
        }
        true
    }

    /// Fits the ensemble to `data` (MOPO's procedure); sets the elites. With `resume`, the
    /// state is checkpointed after every epoch and a matching checkpoint is continued from.
    pub fn train(&mut self, data: &Transitions, rng: &mut TrainRng, progress: bool, resume: Option<&EpochCheckpoint>) -> anyhow::Result<DynamicsReport> {
        let dev = self.device();
        let n = data.len();
        let (o, a) = (self.obs_dim, self.act_dim);
        let obs = Tensor::from_slice(&data.obs).reshape([n as i64, o]).to_device(dev);
        let act = Tensor::from_slice(&data.act).reshape([n as i64, a]).to_device(dev);
        let rew = Tensor::from_slice(&data.rew).reshape([n as i64, 1]).to_device(dev);
        let next = Tensor::from_slice(&data.next_obs).reshape([n as i64, o]).to_device(dev);
        let raw_in = Tensor::cat(&[&obs, &act], -1);
        let targets = Tensor::cat(&[&rew, &(next - &obs)], -1);

        let holdout = ((n as f64 * self.cfg.holdout_ratio) as usize).min(self.cfg.max_holdout).min(n.saturating_sub(1));
        let perm = rng.permutation(n, dev);
        let (hold_idx, train_idx) = (perm.narrow(0, 0, holdout as i64), perm.narrow(0, holdout as i64, (n - holdout) as i64));
        let train_in = raw_in.index_select(0, &train_idx);
        tch::no_grad(|| {
            self.in_mean.copy_(&train_in.mean_dim(0, false, Kind::Float));
            // Constant inputs keep unit scale (MOPO's scaler).
            let std = train_in.std_dim(0, false, false);
            self.in_std.copy_(&std.where_self(&std.ge(1e-12), &std.ones_like()));
        });
        let train_x = self.inputs(&obs.index_select(0, &train_idx), &act.index_select(0, &train_idx));
        let train_y = targets.index_select(0, &train_idx);
        let hold_x = self.inputs(&obs.index_select(0, &hold_idx), &act.index_select(0, &hold_idx));
        let hold_y = targets.index_select(0, &hold_idx);

        let e = self.cfg.members;
        let mut opt = self.optimizer();
        let m = train_x.size()[0] as usize;
        // Each member trains on its own bootstrap of the training set (MOPO).
        let boot = rng.indices(m, e as usize * m, dev).view([e, m as i64]);
        let holdout_mse = |me: &Self| -> Vec<f64> {
            tch::no_grad(|| {
                let (mean, _) = me.forward(&hold_x);
                Vec::<f64>::try_from((mean - hold_y.unsqueeze(0)).square().mean_dim(&[1i64, 2][..], false, Kind::Double)).expect("f64")
            })
        };
        let mut best = holdout_mse(self);
        let mut best_state: Vec<Tensor> = checkpoint::named(&self.vs, "").into_iter().map(|(_, t)| t.detach().copy()).collect();
        let (mut stale, mut epochs, mut wall_before) = (0, 0, Some(0.0));
        if let Some((t, st)) = resume.map(EpochCheckpoint::load).transpose()?.flatten() {
            t.load_into(&self.vs, "")?;
            tch::no_grad(|| -> anyhow::Result<()> {
                for ((name, _), saved) in checkpoint::named(&self.vs, "").iter().zip(best_state.iter_mut()) {
                    saved.copy_(t.get(&format!("best.{name}"), &saved.size())?);
                }
                Ok(())
            })?;
            opt.load_state("adam", &t, st.optimizer_steps)?;
            *rng = TrainRng::from_state(&st.rng).with_context(|| format!("{}: bad rng word_pos", t.path.display()))?;
            (epochs, stale, best, wall_before) = (st.epochs, st.stale, st.best, st.wall_seconds);
            eprintln!("resuming the dynamics ensemble after epoch {epochs}");
        }
        let bar = crate::progress_bar::bar(self.cfg.max_epochs as u64, progress);
        bar.set_position(epochs as u64);
        let (t0, first_epoch) = (std::time::Instant::now(), epochs);
        while stale < self.cfg.patience && epochs < self.cfg.max_epochs {
            // Stopped mid-epoch, the last epoch's checkpoint is where the stage resumes.
            if !self.train_epoch(&mut opt, &train_x, &train_y, &boot, rng, || resume.is_some() && ilq_sim::signals::stop_requested()) {
                bar.abandon();
                let from = if epochs == 0 { "from its start".to_string() } else { format!("after epoch {epochs}, its last checkpoint") };
                return Err(crate::stop::Stopped { stage: format!("in the dynamics stage during epoch {} (it resumes {from})", epochs + 1) }.into());
            }
            epochs += 1;
            let mse = holdout_mse(self);
            let mut improved = false;
            for (k, (&now, prev)) in mse.iter().zip(best.iter_mut()).enumerate() {
                if (*prev - now) / prev.max(1e-12) > self.cfg.min_improvement {
                    *prev = now;
                    improved = true;
                    // Keep this member's best parameters (the ensemble dimension is dim 0).
                    tch::no_grad(|| {
                        for ((name, t), saved) in checkpoint::named(&self.vs, "").iter().zip(best_state.iter_mut()) {
                            if name.starts_with("net.") {
                                saved.get(k as i64).copy_(&t.get(k as i64));
                            }
                        }
                    });
                }
            }
            bar.inc(1);
            bar.set_message(format!("holdout mse {:.4}", mse.iter().copied().fold(f64::INFINITY, f64::min)));
            stale = if improved { 0 } else { stale + 1 };
            if let Some(c) = resume {
                let mut tensors = checkpoint::named(&self.vs, "");
                tensors.extend(checkpoint::named(&self.vs, "best.").into_iter().zip(&best_state).map(|((n, _), t)| (n, t.shallow_clone())));
                tensors.extend(opt.state("adam"));
                let seconds_per_epoch = Some(t0.elapsed().as_secs_f64() / (epochs - first_epoch) as f64);
                let wall_seconds = wall_before.map(|w| w + t0.elapsed().as_secs_f64());
                c.save(
                    &tensors,
                    &EpochState {
                        key: c.key.clone(),
                        epochs,
                        stale,
                        best: best.clone(),
                        rng: rng.state(),
                        optimizer_steps: opt.steps_taken(),
                        seconds_per_epoch,
                        wall_seconds,
                    },
                )?;
            }
        }
        bar.finish_and_clear();
        tch::no_grad(|| {
            for ((name, t), saved) in checkpoint::named(&self.vs, "").iter_mut().zip(&best_state) {
                if name.starts_with("net.") {
                    t.copy_(saved);
                }
            }
        });
        let mut order: Vec<usize> = (0..e as usize).collect();
        order.sort_by(|&i, &j| best[i].total_cmp(&best[j]));
        self.elites = order[..self.cfg.elites].iter().map(|&i| i as i64).collect();
        let wall_seconds = wall_before.map(|w| w + t0.elapsed().as_secs_f64());
        Ok(DynamicsReport { epochs, holdout_mse: best, elites: self.elites.clone(), wall_seconds })
    }

    /// One imagined step: each row's reward and next state come from a random elite's Gaussian
    /// (`sample`), or are its mean (MOPO's deterministic mode: no normal draws).
    pub fn step(&self, obs: &Tensor, act: &Tensor, sample: bool, rng: &mut TrainRng) -> Imagined {
        self.step_rows(obs, act, sample, None, rng)
    }

    /// `step` where `obs` and `act` are the rows of `subset` only: the draws are made for the
    /// whole batch, so each row imagines what `step` on the whole batch would give it.
    pub fn step_rows(&self, obs: &Tensor, act: &Tensor, sample: bool, subset: Option<&Subset>, rng: &mut TrainRng) -> Imagined {
        tch::no_grad(|| {
            let dev = self.device();
            let b = obs.size()[0];
            let drawn_for = subset.map_or(b, |s| s.of);
            let (mean, logvar) = self.forward(&self.inputs(obs, act));
            let std = (logvar * 0.5).exp();
            let uncertainty = std.norm_scalaropt_dim(2, &[-1i64][..], false).max_dim(0, false).0;
            let elites = Tensor::from_slice(&self.elites).to_device(dev);
            let pick = rows_of(subset, &elites.index_select(0, &rng.indices(self.elites.len(), drawn_for as usize, dev)));
            let rows = Tensor::arange(b, (Kind::Int64, dev));
            let (m, s) = (mean.index(&[Some(&pick), Some(&rows)]), std.index(&[Some(&pick), Some(&rows)]));
            let drawn = if sample { m + s * rows_of(subset, &rng.normal(&[drawn_for, 1 + self.obs_dim], dev)) } else { m };
            Imagined { reward: drawn.select(1, 0), next_obs: obs + drawn.narrow(1, 1, self.obs_dim), uncertainty }
        })
    }

    /// Each elite's mean prediction `[elites, B, 1 + obs]` of (reward, next state - state), as
    /// the ensemble is trained on them (no sampling).
    pub fn elite_mean(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        tch::no_grad(|| {
            let (mean, _) = self.forward(&self.inputs(obs, act));
            mean.index_select(0, &Tensor::from_slice(&self.elites).to_device(self.device()))
        })
    }

    /// Each elite's mean next state `[elites, B, obs]` (no sampling).
    pub fn elite_mean_next_obs(&self, obs: &Tensor, act: &Tensor) -> Tensor {
        obs.unsqueeze(0) + self.elite_mean(obs, act).narrow(-1, 1, self.obs_dim)
    }

    pub fn save(&self, path: &std::path::Path) -> Result<(), CheckpointError> {
        let elites = self.elites.iter().map(|e| e.to_string()).collect::<Vec<_>>().join(",");
        checkpoint::save(path, &checkpoint::named(&self.vs, ""), &[("elites".to_string(), elites)].into_iter().collect())
    }

    pub fn load(&mut self, path: &std::path::Path) -> Result<(), CheckpointError> {
        let t = Tensors::load(path)?;
        t.load_into(&self.vs, "")?;
        let bad = |reason: &str| CheckpointError::BadMeta {
            path: path.into(),
            key: "elites".into(),
            value: t.metadata.get("elites").cloned().unwrap_or_default(),
            reason: reason.into(),
        };
        let elites: Vec<i64> = t.meta("elites")?.split(',').map(|s| s.parse().map_err(|_| bad("expected member indices"))).collect::<Result<_, _>>()?;
        if elites.is_empty() || elites.iter().any(|&e| e < 0 || e >= self.cfg.members) {
            return Err(bad("member index out of range"));
        }
        self.elites = elites;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Linear dynamics with a little noise: s' = s + 0.1 (A s + B a), r = s_0 - a_0^2.
    fn data(n: usize, seed: u64) -> Transitions {
        let mut rng = TrainRng::new(seed);
        let s = rng.uniform(&[n as i64, 3], -1.0, 1.0, Device::Cpu);
        let a = rng.uniform(&[n as i64, 2], -1.0, 1.0, Device::Cpu);
        let am = Tensor::from_slice(&[0.5f32, -0.2, 0.1, 0.3, 0.4, -0.6, 0.0, 0.2, 0.1]).reshape([3, 3]);
        let bm = Tensor::from_slice(&[1.0f32, 0.0, -0.5, 0.0, 1.0, 0.5]).reshape([2, 3]);
        let next = &s + (s.matmul(&am) + a.matmul(&bm)) * 0.1 + rng.normal(&[n as i64, 3], Device::Cpu) * 0.01;
        let r = s.select(1, 0) - a.select(1, 0).square() + rng.normal(&[n as i64], Device::Cpu) * 0.01;
        let v = |t: &Tensor| Vec::<f32>::try_from(t.reshape([-1])).unwrap();
        Transitions { obs_dim: 3, act_dim: 2, obs: v(&s), act: v(&a), rew: v(&r), next_obs: v(&next), done: vec![0.0; n], terminal_successors: true }
    }

    #[test]
    fn fits_known_dynamics_and_their_noise() {
        tch::manual_seed(0);
        tch::set_num_threads(1);
        let cfg = DynamicsConfig {
            members: 3,
            elites: 2,
            hidden: 64,
            hidden_layers: 2,
            max_epochs: 100,
            weight_decay: vec![2.5e-5, 5e-5, 1e-4],
            ..Default::default()
        };
        let mut model = Dynamics::new(cfg, 3, 2, Device::Cpu);
        let mut rng = TrainRng::new(1);
        let report = model.train(&data(4000, 2), &mut rng, false, None).unwrap();
        assert_eq!(report.elites.len(), 2);
        let best = report.holdout_mse.iter().copied().fold(f64::INFINITY, f64::min);
        // The targets [r, s' - s] have variance about 0.4 (reward) and 0.003-0.01 (deltas).
        assert!(best < 0.01, "holdout MSE {report:?}");
        // The elites are distinct members with the smallest holdout MSEs: none is worse than
        // the member left out.
        let mut elites = report.elites.clone();
        elites.sort();
        elites.dedup();
        assert_eq!(elites.len(), 2, "{report:?}");
        let worst_elite = elites.iter().map(|&e| report.holdout_mse[e as usize]).fold(f64::NEG_INFINITY, f64::max);
        let left_out = (0..3).find(|m| !elites.contains(m)).unwrap();
        assert!(worst_elite <= report.holdout_mse[left_out as usize], "{report:?}");

        let test = data(500, 3);
        let obs = Tensor::from_slice(&test.obs).reshape([500, 3]);
        let act = Tensor::from_slice(&test.act).reshape([500, 2]);
        let step = model.step(&obs, &act, true, &mut rng);
        let next_err = (step.next_obs - Tensor::from_slice(&test.next_obs).reshape([500, 3])).abs().mean(Kind::Float).double_value(&[]);
        let rew_err = (step.reward - Tensor::from_slice(&test.rew)).abs().mean(Kind::Float).double_value(&[]);
        eprintln!("{report:?}: next-state error {next_err}, reward error {rew_err}");
        assert!(next_err < 0.03 && rew_err < 0.1, "next-state error {next_err}, reward error {rew_err}");
        // The learned variance found the noise: 4 outputs with std 0.01 give a norm near 0.02.
        let u = step.uncertainty.mean(Kind::Float).double_value(&[]);
        assert!((0.01..0.05).contains(&u), "uncertainty {u}");
        // The mean step (MOPO's deterministic mode): each row's successor is one elite's mean
        // prediction, with the same uncertainty.
        let mean_step = model.step(&obs, &act, false, &mut rng);
        let off = (model.elite_mean_next_obs(&obs, &act) - mean_step.next_obs.unsqueeze(0)).abs().amax(&[-1i64][..], false).amin(&[0i64][..], false);
        assert!(off.max().double_value(&[]) < 1e-6, "every row is an elite's mean");
        assert!((mean_step.uncertainty - &step.uncertainty).abs().max().double_value(&[]) < 1e-6);

        // Saved and loaded, it predicts the same.
        let guard = tempfile::Builder::new().prefix("ilq-dynamics-").tempdir().unwrap();
        let path = guard.path().join("model.safetensors");
        model.save(&path).unwrap();
        let mut loaded = Dynamics::new(model.cfg.clone(), 3, 2, Device::Cpu);
        loaded.load(&path).unwrap();
        assert_eq!(loaded.elites, model.elites);
        let (a, b) = (model.step(&obs, &act, true, &mut TrainRng::new(9)), loaded.step(&obs, &act, true, &mut TrainRng::new(9)));
        assert!((a.next_obs - b.next_obs).abs().max().double_value(&[]) < 1e-6);
    }

    #[test]
    fn training_killed_after_an_epoch_resumes_exactly() {
        tch::set_num_threads(1);
        let cfg = |max_epochs| DynamicsConfig {
            members: 3,
            elites: 2,
            hidden: 16,
            hidden_layers: 1,
            max_epochs,
            patience: 100,
            weight_decay: vec![2.5e-5, 1e-4],
            ..Default::default()
        };
        // The initial weights are copied, not re-drawn from libtorch's global generator: tests
        // running in parallel draw from it too, so a re-draw would differ from run to run.
        let init = Dynamics::new(cfg(4), 3, 2, Device::Cpu);
        let train = |max_epochs, dir: &std::path::Path, same_init: bool| {
            let mut model = Dynamics::new(cfg(max_epochs), 3, 2, Device::Cpu);
            if same_init {
                model.vs.copy(&init.vs).unwrap();
            }
            let ckpt = EpochCheckpoint { dir: dir.to_path_buf(), key: serde_json::json!("k") };
            let report = model.train(&data(600, 2), &mut TrainRng::new(5), false, Some(&ckpt)).unwrap();
            (model, report)
        };
        let guard = tempfile::Builder::new().prefix("ilq-dynamics-resume-").tempdir().unwrap();
        let root = guard.path().to_path_buf();
        let (straight_dir, killed_dir) = (root.join("straight"), root.join("killed"));
        std::fs::create_dir_all(&straight_dir).unwrap();
        std::fs::create_dir_all(&killed_dir).unwrap();
        let (straight, a) = train(4, &straight_dir, true);
        // A 2-epoch run leaves the checkpoint of its last epoch, as a run killed there would;
        // the resumed run starts from other initial weights, so only the checkpoint can make it
        // end where the straight run does.
        train(2, &killed_dir, true);
        let p = EpochCheckpoint::saved_progress(&killed_dir).unwrap().expect("the checkpoint of epoch 2");
        assert!(p.epochs == 2 && p.seconds_per_epoch.is_some_and(|s| s > 0.0), "{p:?}");
        let (resumed, b) = train(4, &killed_dir, false);
        assert_eq!((a.epochs, &a.holdout_mse), (b.epochs, &b.holdout_mse));
        for ((n, x), (_, y)) in checkpoint::named(&straight.vs, "").iter().zip(checkpoint::named(&resumed.vs, "")) {
            assert_eq!((x - y).abs().max().double_value(&[]), 0.0, "{n}");
        }
    }
}
