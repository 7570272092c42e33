//! Adam (Kingma and Ba, Algorithm 1) with per-parameter-tensor gradient norm clipping, run on
//! the host over each parameter tensor's buffer, with its state in plain vectors.
//!
//! This is the optimizer of Table VII (Adam, learning rate 1e-3) with the BDQ reference's
//! clipping (`clip_by_norm(g, 10)` per variable). We own it rather than use burn's
//! `AdamConfig` for two reasons, both measured (`docs/PERFORMANCE.md`):
//!
//! - **Speed.** burn's composed tensor operations allocate and traverse a dozen full-size
//!   temporaries per parameter tensor; here it is one pass per tensor, in place.
//! - **Subnormal numbers.** A dead ReLU unit's weights get exactly zero gradient, and their
//!   first moment then decays by `beta_1 = 0.9` per step into f32's subnormal range, where each
//!   operation costs x86-64 and aarch64 CPUs a microcode assist (about 100 cycles). In a
//!   mission run most of the network is such units after a few thousand steps, and the
//!   replay step slowed from 5 ms to 20 ms. Here moments that fall below [`M_FLUSH`] or
//!   [`V_FLUSH`], and gradients below [`G_FLUSH`], are flushed to exactly zero, in code (not
//!   by a CPU mode), so every platform computes the same bits.
//!
//! And one for resuming: the state ([`AdamState`]) serializes, so `train --resume` continues
//! with the very moments it stopped with.
//!
//! Per parameter tensor, at step `t` (counted per tensor, from 1), with gradient `g`:
//!
//! 1. clipping: `g <- g * min(1, c / (||g||_2 + 1e-6))`, skipped when `c = 0`;
//!    then `g_i <- 0` where `|g_i| < G_FLUSH`;
//! 2. moments: `m <- b1 m + (1 - b1) g`, `v <- b2 v + (1 - b2) g^2`, each flushed to zero below
//!    its threshold;
//! 3. step: `p <- p - lr * (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)`.
//!
//! The squared norm is summed in eight fixed lanes (vectorizable, and the same order on every
//! platform).

use super::StateMismatch;
use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use serde::{Deserialize, Serialize};

/// Gradients smaller than this (`2^-50`, about `8.9e-16`) are taken as zero: their squares
/// would be subnormal in the second moment, and against parameters of order `1e-2` they are
/// rounding noise of the backward pass.
pub const G_FLUSH: f32 = pow2(-50);
/// First moments smaller than this (`2^-100`, about `7.9e-31`) become zero: below it the step
/// `lr * m / (sqrt(v) + eps)` of Table VII's learning rate can reach the subnormal range, and a
/// parameter cannot move by it anyway (`2^-100` is below half an ulp of any `|p| > 2^-76`).
pub const M_FLUSH: f32 = pow2(-100);
/// Second moments smaller than this (`2^-120`, about `7.5e-37`) become zero: the smallest
/// contribution a kept gradient makes is `(1 - b2) G_FLUSH^2`, about `2^-110`, so this only
/// ends a long decay towards the subnormal range.
pub const V_FLUSH: f32 = pow2(-120);

/// `2^e` for a normal f32 exponent, exactly.
const fn pow2(e: i32) -> f32 {
    f32::from_bits(((127 + e) as u32) << 23)
}

/// Adam's settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamConfig {
    /// Exponential decay of the first moment (0.9, Kingma and Ba's default).
    pub beta_1: f32,
    /// Exponential decay of the second moment (0.999).
    pub beta_2: f32,
    /// Added to the root of the second moment (1e-8, TensorFlow's default, as the BDQ
    /// reference used).
    pub epsilon: f32,
    /// Per-tensor gradient norm threshold (`0`: no clipping).
    pub clip_norm: f32,
}

impl AdamConfig {
    /// Kingma and Ba's betas with the given epsilon and clipping threshold.
    pub fn new(epsilon: f32, clip_norm: f32) -> Self {
        AdamConfig {
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon,
            clip_norm,
        }
    }
}

/// The moments of one parameter tensor.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Moments {
    /// Steps taken on this tensor.
    pub time: u32,
    /// First moment, one per element.
    pub m: Vec<f32>,
    /// Second moment, one per element.
    pub v: Vec<f32>,
}

/// Adam's state: the moments of every parameter tensor, in the module's visiting order.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct AdamState {
    /// One entry per parameter tensor.
    pub tensors: Vec<Moments>,
}

impl AdamState {
    /// Check that a state read from a file fits `module`: either empty (no step taken yet),
    /// or one entry per parameter tensor, in visiting order, of the tensor's length.
    pub fn check<M: Module>(&self, module: &M) -> Result<(), StateMismatch> {
        if self.tensors.is_empty() {
            return Ok(());
        }
        let mut lengths = ParamLengths(Vec::new());
        module.visit(&mut lengths);
        let ours: Vec<usize> = self.tensors.iter().map(|t| t.m.len()).collect();
        if ours != lengths.0 {
            return Err(StateMismatch(format!(
                "Adam state for {} parameter tensors does not fit this network's {}",
                ours.len(),
                lengths.0.len()
            )));
        }
        if self.tensors.iter().any(|t| t.v.len() != t.m.len()) {
            return Err(StateMismatch(
                "Adam state: first and second moments differ in length".into(),
            ));
        }
        Ok(())
    }
}

/// Collects the element count of every parameter tensor, in visiting order.
struct ParamLengths(Vec<usize>);

impl ModuleVisitor for ParamLengths {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.val().shape().num_elements());
    }
}

/// Adam with its state.
#[derive(Clone, Debug)]
pub struct Adam {
    config: AdamConfig,
    state: AdamState,
    /// Sum of the squared gradient norms (before clipping) of the current or last step: a
    /// diagnostic, not part of the state.
    grad_sq: f64,
}

impl Adam {
    /// A fresh optimizer (moments start at zero on the first step of each tensor).
    pub fn new(config: AdamConfig) -> Self {
        Adam {
            config,
            state: AdamState::default(),
            grad_sq: 0.0,
        }
    }

    /// The global L2 norm of the gradients of the last [`step`](Self::step), before clipping
    /// (`sqrt` of the sum over tensors of their squared norms; 0 before any step).
    pub fn last_grad_norm(&self) -> f32 {
        self.grad_sq.sqrt() as f32
    }

    /// The state, for a checkpoint.
    pub fn state(&self) -> &AdamState {
        &self.state
    }

    /// Continue from a saved state. The next [`step`](Self::step) checks that each tensor's
    /// length matches.
    pub fn set_state(&mut self, state: AdamState) {
        self.state = state;
    }

    /// One step of `module` with learning rate `lr`: every parameter that has a gradient in
    /// `grads` is updated; the rest are left alone.
    ///
    /// # Panics
    ///
    /// If the parameters are not f32, or a restored state's tensor lengths are not the
    /// module's (a checkpoint of another network, which loading rejects before this).
    pub fn step<M: Module>(&mut self, lr: f64, module: M, grads: &mut GradientsParams) -> M {
        self.grad_sq = 0.0;
        module.map(&mut StepMapper {
            adam: self,
            grads,
            lr: lr as f32,
            index: 0,
        })
    }

    /// The update of the `index`-th parameter tensor `p` with gradient `g` (steps 1-3 of the
    /// module documentation). `g` is clipped and flushed in place.
    pub fn update(&mut self, index: usize, lr: f32, p: &mut [f32], g: &mut [f32]) {
        assert_eq!(p.len(), g.len(), "gradient length");
        let c = self.config;
        if index == self.state.tensors.len() {
            self.state.tensors.push(Moments {
                time: 0,
                m: vec![0.0; p.len()],
                v: vec![0.0; p.len()],
            });
        }
        let slot = &mut self.state.tensors[index];
        assert_eq!(slot.m.len(), p.len(), "Adam state of another network");
        let sq = squared_norm(g);
        self.grad_sq += sq as f64;
        if c.clip_norm > 0.0 {
            let coef = clip_from_squared_norm(sq, c.clip_norm);
            if coef < 1.0 {
                g.iter_mut().for_each(|x| *x *= coef);
            }
        }
        slot.time += 1;
        let t = slot.time as i32;
        let bias = [1.0 - c.beta_1.powi(t), 1.0 - c.beta_2.powi(t)];
        let (m, v) = (&mut slot.m[..], &mut slot.v[..]);
        // A bias correction that has rounded to exactly 1 (from step 165 for the first
        // moment and 17 321 for the second, with Kingma and Ba's betas) divides by 1, which
        // leaves every bit as it is: the loops without that division compute the same
        // numbers, and the divisions are much of the loop's cost.
        match (bias[0] == 1.0, bias[1] == 1.0) {
            (false, false) => adam_loop::<true, true>(c, lr, bias, p, g, m, v),
            (true, false) => adam_loop::<false, true>(c, lr, bias, p, g, m, v),
            (false, true) => adam_loop::<true, false>(c, lr, bias, p, g, m, v),
            (true, true) => adam_loop::<false, false>(c, lr, bias, p, g, m, v),
        }
    }
}

/// Steps 2 and 3 of the module documentation over one tensor, `bias` being `1 - b1^t` and
/// `1 - b2^t`; `DIVIDE_1` and `DIVIDE_2` say whether to divide the moments by them (a caller
/// leaves out a division only by exactly 1, which changes no bit).
#[inline(always)]
fn adam_loop<const DIVIDE_1: bool, const DIVIDE_2: bool>(
    c: AdamConfig,
    lr: f32,
    bias: [f32; 2],
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) {
    let (b1, b2, f1, f2) = (c.beta_1, c.beta_2, 1.0 - c.beta_1, 1.0 - c.beta_2);
    for (((p, g), m), v) in p.iter_mut().zip(g).zip(m).zip(v) {
        let g = flush(*g, G_FLUSH);
        *m = flush(b1 * *m + f1 * g, M_FLUSH);
        *v = flush(b2 * *v + f2 * (g * g), V_FLUSH);
        let m_hat = if DIVIDE_1 { *m / bias[0] } else { *m };
        let v_hat = if DIVIDE_2 { *v / bias[1] } else { *v };
        *p -= lr * m_hat / (v_hat.sqrt() + c.epsilon);
    }
}

/// `x`, or zero if `|x| < threshold` (branch-free, so the loop vectorizes).
#[inline]
fn flush(x: f32, threshold: f32) -> f32 {
    if x.abs() < threshold {
        0.0
    } else {
        x
    }
}

/// `min(1, c / (||g||_2 + 1e-6))`, the squared norm summed in eight lanes.
pub fn clip_coefficient(g: &[f32], c: f32) -> f32 {
    clip_from_squared_norm(squared_norm(g), c)
}

/// `min(1, c / (sqrt(sq) + 1e-6))`.
fn clip_from_squared_norm(sq: f32, c: f32) -> f32 {
    (c / (sq.sqrt() + 1e-6)).min(1.0)
}

/// `||g||_2^2`, summed in eight fixed lanes.
fn squared_norm(g: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let chunks = g.chunks_exact(8);
    let rest = chunks.remainder();
    for chunk in chunks {
        for (a, &x) in lanes.iter_mut().zip(chunk) {
            *a += x * x;
        }
    }
    for (a, &x) in lanes.iter_mut().zip(rest) {
        *a += x * x;
    }
    lanes.iter().sum::<f32>()
}

/// Visits the parameters of a module, updating each in place from its gradient.
struct StepMapper<'a> {
    adam: &'a mut Adam,
    grads: &'a mut GradientsParams,
    lr: f32,
    index: usize,
}

impl ModuleMapper for StepMapper<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let Some(grad) = self.grads.remove::<D>(id) else {
            return Param::from_mapped_value(id, tensor, mapper);
        };
        let require_grad = tensor.is_require_grad();
        let inner = tensor.inner();
        let device = inner.device();
        // burn hands the buffer over without a copy when nothing else shares it.
        let mut data = inner.into_data();
        let mut g = grad.into_data();
        let p = data.as_mut_slice::<f32>().expect("f32 parameters");
        let g = g.as_mut_slice::<f32>().expect("f32 gradients");
        self.adam.update(self.index, self.lr, p, g);
        self.index += 1;
        let mut updated = Tensor::<D>::from_data(data, &device).autodiff();
        if require_grad {
            updated = updated.require_grad();
        }
        Param::from_mapped_value(id, updated, mapper)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_by_hand() {
        // p = 1, g = 0.5, lr = 0.1, no clipping: m = 0.05, v = 0.00025; bias corrections 0.1
        // and 0.001 give m^ = 0.5, v^ = 0.25, sqrt = 0.5, step = 0.1 * 0.5 / (0.5 + 1e-8).
        let mut adam = Adam::new(AdamConfig::new(1e-8, 0.0));
        let mut p = [1.0f32];
        adam.update(0, 0.1, &mut p, &mut [0.5]);
        assert!((p[0] - 0.9).abs() < 1e-6, "{}", p[0]);
        let s = &adam.state().tensors[0];
        assert_eq!(s.time, 1);
        // (1 - 0.999 is 0.00100005 in f32.)
        assert!((s.m[0] - 0.05).abs() < 1e-7 && (s.v[0] - 0.00025).abs() < 1e-7);
        // Second step, g = -0.5: m = 0.045 - 0.05 = -0.005, v = 0.00024975 + 0.00025;
        // m^ = -0.005 / 0.19, v^ = 0.00049975 / 0.001999.
        adam.update(0, 0.1, &mut p, &mut [-0.5]);
        let m_hat = -0.005f64 / 0.19;
        let v_hat = 0.000_499_75f64 / (1.0 - 0.999f64 * 0.999);
        let want = 0.9 - 0.1 * m_hat / (v_hat.sqrt() + 1e-8);
        assert!((f64::from(p[0]) - want).abs() < 1e-6, "{} vs {want}", p[0]);
    }

    #[test]
    fn bias_corrections_round_to_one_where_the_comment_says() {
        // The first step at which `1 - beta^t` is exactly 1 in f32, for each beta.
        let first_one = |beta: f32| (1..100_000).find(|&t| 1.0 - beta.powi(t) == 1.0);
        assert_eq!(first_one(0.9), Some(165));
        assert_eq!(first_one(0.999), Some(17_321));
        // And it stays 1 from there (powi only falls).
        assert!((165..1_000).all(|t| 1.0 - 0.9f32.powi(t) == 1.0));
        assert!((17_321..20_000).all(|t| 1.0 - 0.999f32.powi(t) == 1.0));
    }

    #[test]
    fn leaving_out_a_division_by_one_changes_no_bit() {
        // The update against Algorithm 1 written out with both divisions at every step, past
        // both steps where a bias correction becomes 1 (165 and 17 321), on gradients that
        // keep changing sign and size.
        let c = AdamConfig::new(1e-8, 0.0);
        let mut adam = Adam::new(c);
        let mut rng = robocluster_shared::rng::Rng::new(7);
        let (mut p, mut p_ref) = ([0.5f32; 9], [0.5f32; 9]);
        let (mut m, mut v) = ([0.0f32; 9], [0.0f32; 9]);
        for t in 1..=17_400 {
            let mut g = [0.0f32; 9];
            g.iter_mut()
                .for_each(|x| *x = (rng.next_f64() - 0.5) as f32 * 1e-2);
            let (bias_1, bias_2) = (1.0 - c.beta_1.powi(t), 1.0 - c.beta_2.powi(t));
            for i in 0..9 {
                let gi = flush(g[i], G_FLUSH);
                m[i] = flush(c.beta_1 * m[i] + (1.0 - c.beta_1) * gi, M_FLUSH);
                v[i] = flush(c.beta_2 * v[i] + (1.0 - c.beta_2) * (gi * gi), V_FLUSH);
                p_ref[i] -= 1e-3 * (m[i] / bias_1) / ((v[i] / bias_2).sqrt() + c.epsilon);
            }
            adam.update(0, 1e-3, &mut p, &mut g);
            let bits = |x: &[f32; 9]| x.map(f32::to_bits);
            assert_eq!(bits(&p), bits(&p_ref), "step {t}");
        }
    }

    #[test]
    fn thresholds_are_the_powers_of_two() {
        assert_eq!(G_FLUSH, 2f32.powi(-50));
        assert_eq!(M_FLUSH, 2f32.powi(-100));
        assert_eq!(V_FLUSH, 2f32.powi(-120));
        assert!(V_FLUSH.is_normal());
    }

    #[test]
    fn clipping_by_hand() {
        // ||(3, 4)|| = 5; with c = 1 the gradient becomes (0.6, 0.8) (up to the 1e-6).
        assert!((clip_coefficient(&[3.0, 4.0], 1.0) - 0.2).abs() < 1e-7);
        assert_eq!(clip_coefficient(&[3.0, 4.0], 10.0), 1.0);
        // Nine elements: the remainder lane is counted too.
        assert!((clip_coefficient(&[1.0; 9], 1.0) - 1.0 / 3.0).abs() < 1e-6);
        let mut adam = Adam::new(AdamConfig::new(1e-8, 1.0));
        let mut g = [3.0f32, 4.0];
        adam.update(0, 0.1, &mut [0.0, 0.0], &mut g);
        assert!((g[0] - 0.6).abs() < 1e-6 && (g[1] - 0.8).abs() < 1e-6);
    }

    #[test]
    fn moments_never_go_subnormal() {
        // A unit that stops getting gradient: its moments decay and are flushed to exactly 0
        // instead of entering the subnormal range.
        let mut adam = Adam::new(AdamConfig::new(1e-8, 10.0));
        let mut p = [0.3f32, -0.2, 1e-3];
        adam.update(0, 1e-3, &mut p, &mut [1e-3, -2.0, 5e-12]);
        for _ in 0..20_000 {
            adam.update(0, 1e-3, &mut p, &mut [0.0, 0.0, 0.0]);
            let s = &adam.state().tensors[0];
            for x in s.m.iter().chain(&s.v).chain(&p) {
                assert!(*x == 0.0 || x.is_normal(), "{x:e} is subnormal");
            }
        }
        let s = &adam.state().tensors[0];
        assert!(s.m.iter().all(|&m| m == 0.0), "first moments flushed");
        // Tiny gradients are noise, not signal.
        let mut q = [1.0f32];
        Adam::new(AdamConfig::new(1e-8, 0.0)).update(0, 1e-3, &mut q, &mut [1e-17]);
        assert_eq!(q[0], 1.0);
    }

    #[test]
    fn agrees_with_burns_adam() {
        use crate::rl::net::BranchingNetConfig;
        use burn::grad_clipping::GradientClippingConfig;
        use burn::optim::AdamConfig as BurnAdam;
        use burn::tensor::{Device, TensorData};

        let device = Device::flex().autodiff();
        let net = BranchingNetConfig::new(3, vec![2, 3])
            .with_trunk(vec![8])
            .with_value_hidden(4)
            .with_branch_hidden(4)
            .init(7, &device)
            .unwrap();
        let x = Tensor::<2>::from_data(
            TensorData::new(vec![0.1f32, 0.5, -0.3, 0.9, -0.7, 0.2], [2, 3]),
            &device,
        );
        let loss = |n: &crate::rl::net::BranchingQNet| {
            n.forward(x.clone())
                .into_iter()
                .map(|q| (q.clone() * q).sum())
                .reduce(|a, b| a + b)
                .unwrap()
        };
        let mut ours = Adam::new(AdamConfig::new(1e-8, 0.5));
        let mut theirs = BurnAdam::new()
            .with_epsilon(1e-8)
            .with_grad_clipping(Some(GradientClippingConfig::Norm(0.5)))
            .init();
        let (mut a, mut b) = (net.clone(), net);
        for _ in 0..5 {
            let mut ga = GradientsParams::from_grads(loss(&a).backward(), &a);
            a = ours.step(1e-2, a, &mut ga);
            let gb = GradientsParams::from_grads(loss(&b).backward(), &b);
            b = theirs.step(1e-2, b, gb);
        }
        let (qa, qb) = (
            a.q_values(&[0.3, -0.1, 0.4], 1),
            b.q_values(&[0.3, -0.1, 0.4], 1),
        );
        for (x, y) in qa.iter().zip(&qb) {
            assert!((x - y).abs() < 1e-5, "{qa:?} vs {qb:?}");
        }
        assert_ne!(qa, net_q_before(), "the step moved the network");
    }

    /// Q-values of the test network before any step (to show the steps did something).
    fn net_q_before() -> Vec<f32> {
        use crate::rl::net::BranchingNetConfig;
        use burn::tensor::Device;
        BranchingNetConfig::new(3, vec![2, 3])
            .with_trunk(vec![8])
            .with_value_hidden(4)
            .with_branch_hidden(4)
            .init(7, &Device::flex())
            .unwrap()
            .q_values(&[0.3, -0.1, 0.4], 1)
    }
}
