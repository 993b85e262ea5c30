//! The trainer's libtorch networks driving the runtime's MuJoCo envs through the evaluator.

use ilq_sim::policy::PolicyError;
use ilq_sim::{Env, EnvKind, Policy, evaluate};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

/// A randomly initialised tanh MLP, as every actor here is.
struct TorchPolicy {
    net: nn::Sequential,
    _vs: nn::VarStore,
}

impl TorchPolicy {
    fn new(obs: usize, act: usize, seed: i64) -> Self {
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(Device::Cpu);
        let p = vs.root();
        let net = nn::seq()
            .add(nn::linear(&p / "l0", obs as i64, 64, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(&p / "l1", 64, act as i64, Default::default()))
            .add_fn(|x| x.tanh());
        TorchPolicy { net, _vs: vs }
    }
}

impl Policy for TorchPolicy {
    fn act(&mut self, obs: &[f64], action: &mut [f64]) -> Result<(), PolicyError> {
        let x = Tensor::from_slice(obs).to_kind(Kind::Float).unsqueeze(0);
        let y = tch::no_grad(|| self.net.forward(&x)).to_kind(Kind::Double).view([-1]);
        y.f_copy_data(action, action.len())?;
        Ok(())
    }

    fn name(&self) -> String {
        "tch-mlp".into()
    }
}

#[test]
fn a_tch_policy_evaluates_deterministically_in_every_env() {
    ilq_trainer::malloc::tune();
    for kind in EnvKind::ALL {
        let run = || {
            let mut env = Env::new(kind, &ilq_sim::env::default_mjcf_dir(), 11).unwrap();
            let mut policy = TorchPolicy::new(kind.obs_dim(), kind.act_dim(), 3);
            evaluate(&mut env, &mut policy, 2).unwrap()
        };
        let (a, b) = (run(), run());
        assert_eq!(a.returns, b.returns, "{kind}");
        assert_eq!(a.lengths, b.lengths, "{kind}");
        assert_eq!(a.act_nanos.len(), a.steps(), "{kind}: one timing per control step");
        assert!(a.returns.iter().all(|r| r.is_finite()));
    }
}
