//! All training randomness (minibatch indices, policy noise, exploration) comes from one seeded
//! ChaCha stream owned by Rust, so a checkpoint can store its exact position and a resumed run
//! draws the same numbers an uninterrupted one would. libtorch's global generator is used only to
//! initialise weights.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use tch::{Device, Tensor};

pub struct TrainRng {
    rng: ChaCha8Rng,
    buf: Vec<f32>,
}

/// Where a [`TrainRng`] is in its stream.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    /// `u128` does not survive JSON numbers: kept as a decimal string.
    pub word_pos: String,
}

/// The independent random streams of a run, each its run seed XOR the stream's tag, so that a
/// stage reused from the cache (or a check run after training) draws the same numbers as when
/// it ran in line. The tags are the values the committed runs were made with.
#[derive(Clone, Copy, Debug)]
#[repr(u64)]
pub enum Stream {
    /// libtorch's global generator before the dynamics ensemble's weights are created.
    DynamicsInit = 0x5a5a,
    /// libtorch's global generator before the diffusion model's weights are created.
    DiffusionInit = 0x5a5b,
    DynamicsTraining = 0xd1ff_0000,
    DiffusionTraining = 0xd1ff_0001,
    BehaviorSamples = 0xd1ff_0002,
    /// `ilq limitation-check`'s states and draws.
    LimitationCheck = 0x11a1,
    /// `ilq precision-check`'s batches.
    PrecisionCheck = 0x0bf1,
    /// `ilq target-check`'s behavior samples and draws.
    TargetCheck = 0x7a67,
    /// The medium-replay level's replay of a behavior run's training interaction: one stream
    /// per interval between checkpoints (its env and its exploration), see [`Stream::seed_at`].
    BehaviorReplay = 0x5eed_0000,
}

impl Stream {
    /// The seed of this stream for a run seeded `seed`.
    pub fn seed(self, seed: u64) -> u64 {
        seed ^ self as u64
    }

    /// The seed of the `index`-th of a family of streams (the tag plus the index).
    pub fn seed_at(self, seed: u64, index: u64) -> u64 {
        seed ^ (self as u64 + index)
    }
}

impl TrainRng {
    /// The generator of `stream` for a run seeded `seed`.
    pub fn stream(seed: u64, stream: Stream) -> Self {
        TrainRng::new(stream.seed(seed))
    }

    pub fn new(seed: u64) -> Self {
        TrainRng { rng: ChaCha8Rng::seed_from_u64(seed), buf: Vec::new() }
    }

    pub fn state(&self) -> RngState {
        RngState { seed: self.rng.get_seed(), stream: self.rng.get_stream(), word_pos: self.rng.get_word_pos().to_string() }
    }

    pub fn from_state(s: &RngState) -> Result<Self, std::num::ParseIntError> {
        let mut rng = ChaCha8Rng::from_seed(s.seed);
        rng.set_stream(s.stream);
        rng.set_word_pos(s.word_pos.parse()?);
        Ok(TrainRng { rng, buf: Vec::new() })
    }

    fn tensor(&mut self, shape: &[i64], device: Device, mut draw: impl FnMut(&mut ChaCha8Rng) -> f32) -> Tensor {
        let n = shape.iter().product::<i64>() as usize;
        self.buf.clear();
        self.buf.extend((0..n).map(|_| draw(&mut self.rng)));
        Tensor::from_slice(&self.buf).reshape(shape).to_device(device)
    }

    /// Standard normal f32 samples.
    pub fn normal(&mut self, shape: &[i64], device: Device) -> Tensor {
        self.tensor(shape, device, |r| r.sample(StandardNormal))
    }

    /// Uniform f32 samples in [lo, hi).
    pub fn uniform(&mut self, shape: &[i64], lo: f32, hi: f32, device: Device) -> Tensor {
        self.tensor(shape, device, |r| r.random_range(lo..hi))
    }

    /// `count` indices drawn uniformly from `0..n`, as an i64 tensor.
    pub fn indices(&mut self, n: usize, count: usize, device: Device) -> Tensor {
        let idx: Vec<i64> = (0..count).map(|_| self.rng.random_range(0..n as i64)).collect();
        Tensor::from_slice(&idx).to_device(device)
    }

    /// A uniformly random permutation of `0..n` (Fisher-Yates), as an i64 tensor.
    pub fn permutation(&mut self, n: usize, device: Device) -> Tensor {
        let mut p: Vec<i64> = (0..n as i64).collect();
        for i in (1..n).rev() {
            p.swap(i, self.rng.random_range(0..=i));
        }
        Tensor::from_slice(&p).to_device(device)
    }

    /// A uniform integer in `0..n`.
    pub fn below(&mut self, n: u64) -> u64 {
        self.rng.random_range(0..n)
    }
}

/// Rows `rows` (i64 indices) of a batch of `of` rows, for work done on those rows only: random
/// draws are still made for all `of` rows and these rows' kept, so each row gets the draws that
/// the work on the whole batch would have given it.
pub struct Subset {
    pub of: i64,
    pub rows: Tensor,
}

impl Subset {
    /// The subset's rows of `t` (`[of, ...]`).
    pub fn select(&self, t: &Tensor) -> Tensor {
        t.index_select(0, &self.rows)
    }
}

/// `t`, or with a subset its rows of `t`.
pub fn rows_of(subset: Option<&Subset>, t: &Tensor) -> Tensor {
    subset.map_or_else(|| t.shallow_clone(), |s| s.select(t))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_restored_state_continues_the_same_stream() {
        let mut a = TrainRng::new(9);
        let _ = a.normal(&[100], Device::Cpu);
        let saved = serde_json::to_string(&a.state()).unwrap();
        let expect = Vec::<f32>::try_from(a.normal(&[50], Device::Cpu)).unwrap();
        let mut b = TrainRng::from_state(&serde_json::from_str(&saved).unwrap()).unwrap();
        let got = Vec::<f32>::try_from(b.normal(&[50], Device::Cpu)).unwrap();
        assert_eq!(expect, got);
        assert_eq!(a.indices(1000, 5, Device::Cpu).size(), [5]);
    }
}
