//! Calibration: the activation ranges of every layer over the states, and the second
//! moments of every layer's inputs (for GPTQ and the bias correction).

use rayon::prelude::*;
use robocluster_firmware::ptq::Calibration;

use super::{FloatNet, State};

/// The activation ranges of `net` over `states` (the recipe's calibration step: the range of
/// the inputs, the largest output of every layer).
pub fn calibrate(net: &FloatNet, states: &[State]) -> Calibration {
    let chunk = states
        .len()
        .div_ceil(rayon::current_num_threads().max(1))
        .max(1);
    let parts: Vec<Calibration> = states
        .par_chunks(chunk)
        .map(|part| {
            let mut c = Calibration::new();
            for s in part {
                c.observe_input(s);
                for (k, y) in net.activations(s).iter().enumerate() {
                    c.observe_layer(k, y);
                }
            }
            c
        })
        .collect();
    let mut all = Calibration::new();
    for p in &parts {
        all.merge(p);
    }
    all
}

/// Second-order statistics of every layer's input over the statistics states.
pub(super) struct InputStats {
    /// Per input source (`None`: the state; `Some(k)`: layer `k`'s output): `sum x x^T`
    /// (full, row-major) and `sum x`.
    pub(super) moments: Vec<(Option<usize>, Vec<f64>, Vec<f64>)>,
    /// States summed.
    pub(super) n: usize,
}

impl InputStats {
    pub(super) fn of(&self, source: Option<usize>) -> Option<(&[f64], &[f64])> {
        self.moments
            .iter()
            .find(|(s, _, _)| *s == source)
            .map(|(_, h, m)| (h.as_slice(), m.as_slice()))
    }
}

/// States per partial sum of [`input_stats`].
const STATS_CHUNK: usize = 512;

pub(super) fn input_stats(net: &FloatNet, states: &[State], second: bool) -> InputStats {
    let mut sources: Vec<Option<usize>> = (0..net.layers.len()).map(|k| net.input_of(k)).collect();
    sources.sort();
    sources.dedup();
    let width = |s: Option<usize>| s.map_or(net.config.inputs, |k| net.layers[k].outputs);
    let zero = || InputStats {
        moments: sources
            .iter()
            .map(|&s| {
                let n = width(s);
                (
                    s,
                    if second {
                        vec![0f64; n * n]
                    } else {
                        Vec::new()
                    },
                    vec![0f64; n],
                )
            })
            .collect(),
        n: 0,
    };
    let add = |mut acc: InputStats, s: &State| {
        let acts = net.activations(s);
        for (src, h, m) in acc.moments.iter_mut() {
            let x: &[f32] = match src {
                None => s,
                Some(k) => &acts[*k],
            };
            let n = x.len();
            for (i, &xi) in x.iter().enumerate() {
                if xi == 0.0 {
                    continue;
                }
                m[i] += f64::from(xi);
                if second {
                    let xi = f64::from(xi);
                    let row = &mut h[i * n..(i + 1) * n];
                    for (hij, &xj) in row.iter_mut().zip(x).skip(i) {
                        *hij += xi * f64::from(xj);
                    }
                }
            }
        }
        acc.n += 1;
        acc
    };
    // Fixed chunks summed in order: the same sums, bit for bit, whatever the thread count.
    let parts: Vec<InputStats> = states
        .par_chunks(STATS_CHUNK)
        .map(|part| part.iter().fold(zero(), add))
        .collect();
    let mut stats = zero();
    for b in parts {
        for ((_, h, m), (_, h2, m2)) in stats.moments.iter_mut().zip(b.moments) {
            h.iter_mut().zip(h2).for_each(|(x, y)| *x += y);
            m.iter_mut().zip(m2).for_each(|(x, y)| *x += y);
        }
        stats.n += b.n;
    }
    // Mirror the upper triangle.
    for (src, h, _) in stats.moments.iter_mut() {
        if h.is_empty() {
            continue;
        }
        let n = width(*src);
        for i in 0..n {
            for j in 0..i {
                h[i * n + j] = h[j * n + i];
            }
        }
    }
    stats
}
