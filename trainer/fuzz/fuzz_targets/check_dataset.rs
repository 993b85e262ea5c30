//! Any arrays as a D4RL file's (the HDF5 layer bypassed): `D4rlData::from_arrays` returns a
//! typed error or data on which every later step (`qlearning`, episodes, the env checks and the
//! summary) runs without a panic and within the file's rows.
#![no_main]

use std::path::Path;

use ilq_sim::EnvKind;
use ilq_trainer::data::dataset::{Array, Arrays, D4rlData};
use libfuzzer_sys::fuzz_target;

/// Takes bytes from the front of the input; zeros once it is used up.
struct Bytes<'a>(&'a [u8]);

impl Bytes<'_> {
    fn byte(&mut self) -> u8 {
        let (b, rest) = self.0.split_first().map_or((0, &[][..]), |(b, r)| (*b, r));
        self.0 = rest;
        b
    }

    fn f32(&mut self) -> f32 {
        // Mostly small values, sometimes any bit pattern (NaN, inf, huge).
        match self.byte() % 8 {
            0 => f32::from_le_bytes([self.byte(), self.byte(), self.byte(), self.byte()]),
            k => (self.byte() as f32 - 128.0) / (k as f32 * 16.0),
        }
    }

    /// A shape near `[n, w]`: now and then another rank or another size.
    fn shape(&mut self, n: usize, w: Option<usize>) -> Vec<usize> {
        let mut s = vec![n];
        if let Some(w) = w {
            s.push(w);
        }
        match self.byte() % 16 {
            0 => s[0] = self.byte() as usize % 8,
            1 => s.push(1),
            2 => s.truncate(1),
            3 if s.len() == 2 => s[1] = self.byte() as usize % 20,
            _ => {}
        }
        s
    }

    fn floats(&mut self, n: usize, w: Option<usize>) -> Array<f32> {
        let shape = self.shape(n, w);
        let len = shape.iter().product::<usize>().min(4096);
        Array { shape, values: (0..len).map(|_| self.f32()).collect() }
    }

    fn flags(&mut self, n: usize) -> Array<f64> {
        let shape = self.shape(n, None);
        let len = shape.iter().product::<usize>().min(4096);
        let values = (0..len).map(|_| match self.byte() {
            b if b < 200 => 0.0,
            b if b < 250 => 1.0,
            b => b as f64 / 100.0,
        });
        Array { shape, values: values.collect() }
    }
}

fuzz_target!(|data: &[u8]| {
    let mut b = Bytes(data);
    let env = [None, Some(EnvKind::Hopper), Some(EnvKind::Walker2d), Some(EnvKind::HalfCheetah)][b.byte() as usize % 4];
    let n = b.byte() as usize % 40;
    let (o, a) = env.map_or((1 + b.byte() as usize % 12, 1 + b.byte() as usize % 6), |e| (e.obs_dim(), e.act_dim()));
    let arrays = Arrays {
        observations: b.floats(n, Some(o)),
        actions: b.floats(n, Some(a)),
        rewards: b.floats(n, None),
        terminals: b.flags(n),
        timeouts: b.flags(n),
        next_observations: (b.byte() % 2 == 0).then(|| b.floats(n, Some(o))),
        ..Arrays::default()
    };
    let path = Path::new("fuzz.hdf5");
    let Ok(d) = D4rlData::from_arrays(path, arrays, env) else { return };
    let rows = d.len();
    assert!(rows > 0 && d.observations.len() == rows * d.obs_dim && d.actions.len() == rows * d.act_dim);
    let t = d.qlearning();
    assert!(t.len() <= rows && t.obs.len() == t.len() * d.obs_dim && t.next_obs.len() == t.obs.len());
    let episodes = d.episodes();
    assert!(episodes.iter().all(|(r, _)| r.end <= rows));
    let _ = t.state_stats();
    if let Some(env) = env.or_else(|| d.infer_env(path)) {
        if d.check_env(path, env).is_ok() {
            let _ = d.summary(path, env);
        }
    }
});
