//! The dataset on the device, from which every learner and the behavior model draw their minibatches.

use tch::{Device, Tensor};

use crate::data::batch::Batch;
use crate::data::dataset::Transitions;

/// The dataset on the device, as Q-learning transitions (states normalised if the algorithm
/// does).
pub struct DeviceData {
    pub n: usize,
    pub obs: Tensor,
    pub act: Tensor,
    rew: Tensor,
    next_obs: Tensor,
    done: Tensor,
}

impl DeviceData {
    pub fn new(t: &Transitions, norm: Option<&(Vec<f32>, Vec<f32>)>, device: Device) -> DeviceData {
        let (n, o, a) = (t.len() as i64, t.obs_dim as i64, t.act_dim as i64);
        let m = |v: &[f32], w: i64| Tensor::from_slice(v).reshape([n, w]).to_device(device);
        let states = |v: &[f32]| match norm {
            Some((mean, std)) => (m(v, o) - Tensor::from_slice(mean).to_device(device)) / Tensor::from_slice(std).to_device(device),
            None => m(v, o),
        };
        DeviceData {
            n: t.len(),
            obs: states(&t.obs),
            act: m(&t.act, a),
            rew: m(&t.rew, 1).view([-1]),
            next_obs: states(&t.next_obs),
            done: m(&t.done, 1).view([-1]),
        }
    }

    pub fn batch(&self, idx: &Tensor) -> Batch {
        Batch {
            obs: self.obs.index_select(0, idx),
            act: self.act.index_select(0, idx),
            rew: self.rew.index_select(0, idx),
            next_obs: self.next_obs.index_select(0, idx),
            done: self.done.index_select(0, idx),
        }
    }
}
