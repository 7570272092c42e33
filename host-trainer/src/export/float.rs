//! The float BDQ as plain `f32` loops over its layers ([`FloatNet`]), with the exporter's
//! function-preserving transformations (advantage centring, cross-layer equalization).

use rayon::prelude::*;
use robocluster_firmware::ptq;

use super::State;
use crate::rl::net::{BranchingNetConfig, BranchingQNet, LayerWeights};

/// The float BDQ as plain `f32` loops over its layers (the order of
/// [`BranchingQNet::layers`]), to record every layer's activations for calibration and to
/// apply the exporter's function-preserving transformations.
#[derive(Clone, Debug)]
pub struct FloatNet {
    pub(super) config: BranchingNetConfig,
    pub(super) layers: Vec<LayerWeights>,
}

/// Every layer's output for one state, in file order (hidden layers after their ReLU).
pub type Activations = Vec<Vec<f32>>;

impl FloatNet {
    /// The layers of `net`.
    pub fn new(net: &BranchingQNet) -> Self {
        FloatNet {
            config: net.config().clone(),
            layers: net.layers(),
        }
    }

    /// The network's sizes.
    pub fn config(&self) -> &BranchingNetConfig {
        &self.config
    }

    /// The layers, in file order.
    pub fn layers(&self) -> &[LayerWeights] {
        &self.layers
    }

    pub(super) fn trunk_len(&self) -> usize {
        self.config.trunk.len()
    }

    /// `true` if layer `k` is a hidden (ReLU) layer: a trunk layer or a head's hidden layer.
    pub(super) fn is_hidden(&self, k: usize) -> bool {
        let t = self.trunk_len();
        k < t || (k - t) % 2 == 0
    }

    /// The layer whose output layer `k` reads (`None`: the state).
    pub(super) fn input_of(&self, k: usize) -> Option<usize> {
        let t = self.trunk_len();
        if k < t {
            k.checked_sub(1)
        } else if (k - t) % 2 == 0 {
            t.checked_sub(1)
        } else {
            Some(k - 1)
        }
    }

    /// The layers that read the output of hidden layer `k`.
    fn consumers(&self, k: usize) -> Vec<usize> {
        (0..self.layers.len())
            .filter(|&j| self.input_of(j) == Some(k))
            .collect()
    }

    fn apply(l: &LayerWeights, x: &[f32], relu: bool) -> Vec<f32> {
        ptq::dense_f32(&l.weight, &l.bias, l.inputs, x, relu).collect()
    }

    /// Every layer's output for `state`, in file order: trunk layers, value hidden, `[V]`,
    /// then each branch's hidden layer and its advantages `A_d(.)`.
    pub fn activations(&self, state: &[f32]) -> Activations {
        let mut out: Activations = Vec::with_capacity(self.layers.len());
        for (k, l) in self.layers.iter().enumerate() {
            let y = {
                let x = match self.input_of(k) {
                    None => state,
                    Some(i) => out.get(i).map_or(&[][..], |v| v.as_slice()),
                };
                Self::apply(l, x, self.is_hidden(k))
            };
            out.push(y);
        }
        out
    }

    /// Cross-layer equalization (Nagel et al., ICCV 2019), which leaves the network's function
    /// unchanged: ReLU commutes with positive scaling, so output channel `c` of a hidden layer
    /// can be multiplied by `r_c` (its weights and bias) if the column `c` of every layer
    /// reading it is divided by `r_c`. With `r_c = (M / m_c)^strength` (`m_c` the channel's
    /// calibrated maximum, `M` the layer's, capped at 256), the channels' ranges are brought
    /// toward the layer's, so that the layer's one int8 scale resolves them all.
    /// `trunk` is the strength for the trunk layers, `heads` for the heads' hidden layers.
    pub fn equalize(&mut self, states: &[State], trunk: f32, heads: f32) {
        if (trunk <= 0.0 && heads <= 0.0) || states.is_empty() {
            return;
        }
        let maxes = self.channel_max(states);
        for (k, m) in maxes.iter().enumerate() {
            if !self.is_hidden(k) {
                continue;
            }
            let strength = if k < self.trunk_len() { trunk } else { heads };
            if strength <= 0.0 {
                continue;
            }
            let top = m.iter().copied().fold(0f32, f32::max);
            if top <= 0.0 {
                continue;
            }
            let r: Vec<f32> = m
                .iter()
                .map(|&mc| {
                    if mc > 0.0 {
                        (top / mc).powf(strength).clamp(1.0, 256.0)
                    } else {
                        1.0
                    }
                })
                .collect();
            let l = &mut self.layers[k];
            let cols = l.inputs;
            for ((row, b), &rc) in l.weight.chunks_exact_mut(cols).zip(&mut l.bias).zip(&r) {
                row.iter_mut().for_each(|w| *w *= rc);
                *b *= rc;
            }
            for j in self.consumers(k) {
                let l = &mut self.layers[j];
                for row in l.weight.chunks_exact_mut(l.inputs) {
                    for (w, &rc) in row.iter_mut().zip(&r) {
                        *w /= rc;
                    }
                }
            }
        }
    }

    /// Centres every branch's advantage layer: subtracts from each output row (and bias) the
    /// mean over the branch's sub-actions. `A_d(a)` then moves by the same amount for every
    /// `a`, so `Q_d = V + A_d - mean A_d` and the argmax are unchanged (eq. 13 is invariant),
    /// while a component common to the rows no longer takes up the int8 range.
    pub fn center_advantages(&mut self) {
        let t = self.trunk_len();
        for k in (t + 3..self.layers.len()).step_by(2) {
            let l = &mut self.layers[k];
            let (rows, cols) = (l.outputs, l.inputs);
            if rows == 0 || cols == 0 {
                continue;
            }
            let mut mean = vec![0f64; cols];
            for row in l.weight.chunks_exact(cols) {
                for (m, &w) in mean.iter_mut().zip(row) {
                    *m += f64::from(w) / rows as f64;
                }
            }
            let mb = l.bias.iter().map(|&b| f64::from(b)).sum::<f64>() / rows as f64;
            for row in l.weight.chunks_exact_mut(cols) {
                for (w, &m) in row.iter_mut().zip(&mean) {
                    *w = (f64::from(*w) - m) as f32;
                }
            }
            for b in l.bias.iter_mut() {
                *b = (f64::from(*b) - mb) as f32;
            }
        }
    }

    /// The largest output of every channel of every layer over `states`.
    fn channel_max(&self, states: &[State]) -> Vec<Vec<f32>> {
        let zero: Vec<Vec<f32>> = self.layers.iter().map(|l| vec![0f32; l.outputs]).collect();
        states
            .par_iter()
            .fold(
                || zero.clone(),
                |mut m, s| {
                    for (mk, y) in m.iter_mut().zip(self.activations(s)) {
                        for (a, b) in mk.iter_mut().zip(y) {
                            *a = a.max(b.abs());
                        }
                    }
                    m
                },
            )
            .reduce(
                || zero.clone(),
                |mut a, b| {
                    for (x, y) in a.iter_mut().zip(b) {
                        for (p, q) in x.iter_mut().zip(y) {
                            *p = p.max(q);
                        }
                    }
                    a
                },
            )
    }
}
