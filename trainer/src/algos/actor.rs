//! Actor files: the tanh-Gaussian actor's weights plus the metadata that says what they are, and
//! the adapter that lets the runtime's evaluator drive a libtorch actor.

use std::collections::HashMap;
use std::path::Path;

use ilq_sim::policy::PolicyError;
use ilq_sim::{EnvKind, Policy};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::algos::nets::GaussianActor;
use crate::checkpoint::{self, CheckpointError, Tensors};

/// A loaded actor and the env it was trained for.
pub struct ActorFile {
    pub env: EnvKind,
    pub hidden: Vec<i64>,
    pub vs: VarStore,
    pub actor: GaussianActor,
    pub metadata: HashMap<String, String>,
}

/// Writes `actor` (the variables of `vs`) with its description; `extra` adds metadata such as
/// the training step.
pub fn save(path: &Path, vs: &VarStore, env: EnvKind, hidden: &[i64], extra: &[(&str, String)]) -> Result<(), CheckpointError> {
    let mut meta = HashMap::from([
        ("format".to_string(), "ilq-actor/1".to_string()),
        ("kind".to_string(), "tanh_gaussian_actor".to_string()),
        ("env".to_string(), env.name().to_string()),
        ("obs_dim".to_string(), env.obs_dim().to_string()),
        ("act_dim".to_string(), env.act_dim().to_string()),
        ("hidden".to_string(), hidden.iter().map(|h| h.to_string()).collect::<Vec<_>>().join(",")),
        ("activation".to_string(), "relu".to_string()),
    ]);
    meta.extend(extra.iter().map(|(k, v)| (k.to_string(), v.clone())));
    checkpoint::save(path, &checkpoint::named(vs, ""), &meta)
}

pub fn load(path: &Path, device: Device) -> Result<ActorFile, CheckpointError> {
    let t = Tensors::load(path)?;
    let bad = |key: &str, reason: String| CheckpointError::BadMeta {
        path: path.to_path_buf(),
        key: key.into(),
        value: t.metadata.get(key).cloned().unwrap_or_default(),
        reason,
    };
    if t.meta("format")? != "ilq-actor/1" {
        return Err(bad("format", "expected ilq-actor/1".into()));
    }
    let env: EnvKind = t.meta("env")?.parse().map_err(|e: ilq_sim::env_kind::UnknownEnv| bad("env", e.to_string()))?;
    let hidden: Vec<i64> = t
        .meta("hidden")?
        .split(',')
        .map(|h| h.parse::<i64>().ok().filter(|&h| h > 0))
        .collect::<Option<_>>()
        .ok_or_else(|| bad("hidden", "expected comma-separated positive widths".into()))?;
    for (key, want) in [("obs_dim", env.obs_dim()), ("act_dim", env.act_dim())] {
        if t.meta_parse::<usize>(key)? != want {
            return Err(bad(key, format!("{env} has {key} {want}")));
        }
    }
    let vs = VarStore::new(device);
    let actor = GaussianActor::new(&vs.root(), env.obs_dim() as i64, &hidden, env.act_dim() as i64);
    t.load_into(&vs, "")?;
    Ok(ActorFile { env, hidden, vs, actor, metadata: t.metadata })
}

/// The deterministic action `tanh(mean)` of a libtorch actor, for the closed-loop evaluator.
pub struct TorchPolicy<'a> {
    pub actor: &'a GaussianActor,
    pub device: Device,
    pub name: String,
}

impl Policy for TorchPolicy<'_> {
    fn act(&mut self, obs: &[f64], action: &mut [f64]) -> Result<(), PolicyError> {
        let x = Tensor::from_slice(obs).to_kind(Kind::Float).to_device(self.device).unsqueeze(0);
        let a = tch::no_grad(|| self.actor.deterministic(&x)).to_kind(Kind::Double).to_device(Device::Cpu);
        a.view([-1]).f_copy_data(action, action.len())?;
        Ok(())
    }

    fn name(&self) -> String {
        self.name.clone()
    }
}
