//! A fixed-capacity ring buffer of transitions for online SAC.

use std::collections::HashMap;
use std::path::Path;

use tch::{Device, Tensor};

use crate::checkpoint::{self, CheckpointError, Tensors};
use crate::data::batch::Batch;
use crate::rng::TrainRng;

pub struct Replay {
    obs_dim: usize,
    act_dim: usize,
    cap: usize,
    len: usize,
    pos: usize,
    obs: Vec<f32>,
    act: Vec<f32>,
    rew: Vec<f32>,
    next_obs: Vec<f32>,
    done: Vec<f32>,
}

impl Replay {
    pub fn new(cap: usize, obs_dim: usize, act_dim: usize) -> Replay {
        Replay {
            obs_dim,
            act_dim,
            cap,
            len: 0,
            pos: 0,
            obs: vec![0.0; cap * obs_dim],
            act: vec![0.0; cap * act_dim],
            rew: vec![0.0; cap],
            next_obs: vec![0.0; cap * obs_dim],
            done: vec![0.0; cap],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// `terminal`: the env terminated (not a time-limit truncation).
    pub fn push(&mut self, obs: &[f32], act: &[f32], rew: f32, next_obs: &[f32], terminal: bool) {
        let (i, o, a) = (self.pos, self.obs_dim, self.act_dim);
        self.obs[i * o..(i + 1) * o].copy_from_slice(obs);
        self.act[i * a..(i + 1) * a].copy_from_slice(act);
        self.next_obs[i * o..(i + 1) * o].copy_from_slice(next_obs);
        self.rew[i] = rew;
        self.done[i] = terminal as u8 as f32;
        self.pos = (self.pos + 1) % self.cap;
        self.len = (self.len + 1).min(self.cap);
    }

    pub fn sample(&self, n: usize, rng: &mut TrainRng, device: Device) -> Batch {
        let idx: Vec<usize> = (0..n).map(|_| rng.below(self.len as u64) as usize).collect();
        let gather = |src: &[f32], width: usize| -> Tensor {
            let mut out = Vec::with_capacity(n * width);
            for &i in &idx {
                out.extend_from_slice(&src[i * width..(i + 1) * width]);
            }
            let t = Tensor::from_slice(&out);
            let t = if width == 1 { t } else { t.reshape([n as i64, width as i64]) };
            t.to_device(device)
        };
        Batch {
            obs: gather(&self.obs, self.obs_dim),
            act: gather(&self.act, self.act_dim),
            rew: gather(&self.rew, 1),
            next_obs: gather(&self.next_obs, self.obs_dim),
            done: gather(&self.done, 1),
        }
    }

    /// Saves the filled part, oldest first, with `step` in the metadata.
    pub fn save(&self, path: &Path, step: usize) -> Result<(), CheckpointError> {
        let order: Vec<usize> = if self.len < self.cap { (0..self.len).collect() } else { (self.pos..self.cap).chain(0..self.pos).collect() };
        let rows = |src: &[f32], w: usize| -> Tensor {
            let mut out = Vec::with_capacity(self.len * w);
            for &i in &order {
                out.extend_from_slice(&src[i * w..(i + 1) * w]);
            }
            Tensor::from_slice(&out).reshape([self.len as i64, w as i64])
        };
        let tensors = vec![
            ("obs".to_string(), rows(&self.obs, self.obs_dim)),
            ("act".to_string(), rows(&self.act, self.act_dim)),
            ("rew".to_string(), rows(&self.rew, 1)),
            ("next_obs".to_string(), rows(&self.next_obs, self.obs_dim)),
            ("done".to_string(), rows(&self.done, 1)),
        ];
        checkpoint::save(path, &tensors, &HashMap::from([("step".to_string(), step.to_string())]))
    }

    /// Loads a buffer saved at `step`; `None` if the file is from another step.
    pub fn load(path: &Path, step: usize, cap: usize, obs_dim: usize, act_dim: usize) -> Result<Option<Replay>, CheckpointError> {
        let t = Tensors::load(path)?;
        if t.meta_parse::<usize>("step")? != step {
            return Ok(None);
        }
        let n = t.tensors.get("rew").map(|r| r.size()[0]).unwrap_or(0);
        let mut r = Replay::new(cap, obs_dim, act_dim);
        let get =
            |name: &str, w: usize| -> Result<Vec<f32>, CheckpointError> { Ok(Vec::<f32>::try_from(t.get(name, &[n, w as i64])?.reshape([-1])).expect("f32")) };
        let (obs, act, rew, next_obs, done) = (get("obs", obs_dim)?, get("act", act_dim)?, get("rew", 1)?, get("next_obs", obs_dim)?, get("done", 1)?);
        for i in 0..n as usize {
            r.push(
                &obs[i * obs_dim..(i + 1) * obs_dim],
                &act[i * act_dim..(i + 1) * act_dim],
                rew[i],
                &next_obs[i * obs_dim..(i + 1) * obs_dim],
                done[i] > 0.5,
            );
        }
        Ok(Some(r))
    }
}
