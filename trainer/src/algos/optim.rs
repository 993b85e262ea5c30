//! Adam (Kingma & Ba, as `torch.optim.Adam`, with optional L2 weight decay per parameter), written
//! here because tch's optimizer cannot save or restore its moment estimates, which an exactly
//! resumable run needs.

use tch::Tensor;

pub struct Adam {
    params: Vec<(String, Tensor, f64)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    step: i64,
    pub lr: f64,
    pub betas: (f64, f64),
    pub eps: f64,
}

impl Adam {
    /// `params`: (name, tensor, L2 weight decay). Names key the saved state.
    pub fn new(params: Vec<(String, Tensor, f64)>, lr: f64) -> Self {
        let m = params.iter().map(|(_, p, _)| p.zeros_like()).collect();
        let v = params.iter().map(|(_, p, _)| p.zeros_like()).collect();
        Adam { params, m, v, step: 0, lr, betas: (0.9, 0.999), eps: 1e-8 }
    }

    /// Every variable of a var store, in name order, without weight decay.
    pub fn for_vars(vs: &tch::nn::VarStore, lr: f64) -> Self {
        let mut vars: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        Adam::new(vars.into_iter().map(|(n, t)| (n, t, 0.0)).collect(), lr)
    }

    pub fn zero_grad(&mut self) {
        for (_, p, _) in &mut self.params {
            p.zero_grad();
        }
    }

    /// Backpropagates `loss` and applies one update.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step();
    }

    pub fn step(&mut self) {
        self.step += 1;
        let (b1, b2) = self.betas;
        let bc1 = 1.0 - b1.powi(self.step as i32);
        let bc2 = 1.0 - b2.powi(self.step as i32);
        tch::no_grad(|| {
            for ((_, p, wd), (m, v)) in self.params.iter_mut().zip(self.m.iter_mut().zip(self.v.iter_mut())) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let g = if *wd > 0.0 { g + &*p * *wd } else { g };
                let _ = m.lerp_(&g, 1.0 - b1); // m = b1 m + (1 - b1) g
                let _ = v.g_mul_scalar_(b2).addcmul_(&g, &(&g * (1.0 - b2))); // v = b2 v + (1 - b2) g^2
                let denom = v.sqrt() / bc2.sqrt() + self.eps;
                let _ = p.addcdiv_(&(&*m * (-self.lr / bc1)), &denom);
            }
        });
    }

    pub fn steps_taken(&self) -> i64 {
        self.step
    }

    /// The moment estimates as named tensors (`{prefix}.m.{param}`, `{prefix}.v.{param}`).
    pub fn state(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(2 * self.params.len());
        for ((name, _, _), (m, v)) in self.params.iter().zip(self.m.iter().zip(&self.v)) {
            out.push((format!("{prefix}.m.{name}"), m.shallow_clone()));
            out.push((format!("{prefix}.v.{name}"), v.shallow_clone()));
        }
        out
    }

    /// Restores what [`Adam::state`] saved, and the step count.
    pub fn load_state(&mut self, prefix: &str, tensors: &crate::checkpoint::Tensors, step: i64) -> Result<(), crate::checkpoint::CheckpointError> {
        tch::no_grad(|| -> Result<(), crate::checkpoint::CheckpointError> {
            for ((name, _, _), (m, v)) in self.params.iter().zip(self.m.iter_mut().zip(self.v.iter_mut())) {
                m.copy_(tensors.get(&format!("{prefix}.m.{name}"), &m.size())?);
                v.copy_(tensors.get(&format!("{prefix}.v.{name}"), &v.size())?);
            }
            Ok(())
        })?;
        self.step = step;
        Ok(())
    }
}
