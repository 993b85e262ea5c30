//! An ILQ run folder opened for inspection (`ilq fall-check`, `limitation-check`,
//! `precision-check`): its origin and config, and on request its frozen pre-trained models, its
//! latest learner state and its dataset's transitions.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use tch::Device;

use crate::algos::algo::AlgoConfig;
use crate::algos::ilq::{Ilq, IlqConfig};
use crate::checkpoint::{self, Tensors};
use crate::data::dataset::{D4rlData, Transitions};
use crate::pretrain::diffusion::DiffusionBehavior;
use crate::pretrain::dynamics::{Dynamics, DynamicsReport};
use crate::run::run_dir::RunOrigin;
use crate::run::run_dir::RunState;

pub struct IlqRunDir {
    pub dir: PathBuf,
    pub origin: RunOrigin,
    pub cfg: IlqConfig,
}

impl IlqRunDir {
    /// The run in `dir`; `what` names what the caller needs of an ILQ run, for the refusal of
    /// another algorithm's.
    pub fn open(dir: &Path, what: &str) -> anyhow::Result<IlqRunDir> {
        let (origin, cfg) = crate::run::train::resume_request(dir, None)?;
        let AlgoConfig::Ilq(cfg) = cfg else { bail!("{}: an {} run has no {what} (expected an ilq run)", dir.display(), origin.algorithm) };
        Ok(IlqRunDir { dir: dir.to_path_buf(), origin, cfg })
    }

    /// (observation, action) sizes of its env.
    pub fn dims(&self) -> (i64, i64) {
        (self.origin.env.obs_dim() as i64, self.origin.env.act_dim() as i64)
    }

    pub fn dynamics(&self, device: Device) -> anyhow::Result<Dynamics> {
        let (o, a) = self.dims();
        let mut d = Dynamics::new(self.cfg.dynamics.clone(), o, a, device);
        d.load(&self.dir.join("pretrained/dynamics.safetensors"))
            .with_context(|| format!("{}: the dynamics stage is not trained yet or not readable", self.dir.display()))?;
        Ok(d)
    }

    /// What the dynamics stage's training recorded (`pretrained/dynamics.json`).
    pub fn dynamics_report(&self) -> anyhow::Result<DynamicsReport> {
        let path = self.dir.join("pretrained/dynamics.json");
        let text = std::fs::read_to_string(&path).with_context(|| format!("{}: not readable", path.display()))?;
        serde_json::from_str(&text).with_context(|| format!("{}: not a dynamics report (epochs, holdout_mse, elites)", path.display()))
    }

    pub fn diffusion(&self, device: Device) -> anyhow::Result<DiffusionBehavior> {
        let (o, a) = self.dims();
        let mut d = DiffusionBehavior::new(self.cfg.diffusion.clone(), o, a, device);
        d.load(&self.dir.join("pretrained/diffusion.safetensors"))
            .with_context(|| format!("{}: the diffusion stage is not trained yet or not readable", self.dir.display()))?;
        Ok(d)
    }

    /// The actor, critics and targets of its latest checkpoint.
    pub fn learner(&self, device: Device) -> anyhow::Result<Ilq> {
        let (o, a) = self.dims();
        let path = self.dir.join(crate::run::run_dir::STATE);
        let st: RunState = checkpoint::read_state(&path)?.with_context(|| format!("{}: no checkpoint yet", self.dir.display()))?;
        let mut ilq = Ilq::new(self.cfg.clone(), o, a, device);
        ilq.ac.load_state(&Tensors::load(&path)?, &st.optimizer_steps)?;
        Ok(ilq)
    }

    /// The Q-learning transitions of the dataset it was started on.
    pub fn transitions(&self) -> anyhow::Result<Transitions> {
        Ok(D4rlData::read(&self.origin.dataset, Some(self.origin.env))?.qlearning())
    }
}
