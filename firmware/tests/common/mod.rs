//! Helpers of the firmware's integration tests: owned networks (what the host trainer holds)
//! and their borrowed views, the seeded generator (shared's `rng::Rng`, re-exported), a float BDQ with its reference forward pass
//! and a post-training quantizer built on `robocluster_firmware::quant` (a worked example of
//! the exporter).
#![allow(dead_code)]

use robocluster_firmware::format::{self, HeadRef, LayerRef, NetworkRef, TopologyRef};
use robocluster_firmware::ptq;
use robocluster_firmware::quant::{self, ActivationWidth, QuantParams};
use robocluster_firmware::{Decision, Model, Topology};
pub use robocluster_shared::rng::Rng;

/// A quantized layer in owned buffers.
#[derive(Clone, Debug)]
pub struct Layer {
    pub rows: usize,
    pub cols: usize,
    pub weights: Vec<i8>,
    pub bias: Vec<i32>,
    pub multiplier: Vec<i32>,
    pub shift: Vec<i8>,
    pub output: QuantParams,
}

impl Layer {
    pub fn view(&self) -> LayerRef<'_> {
        LayerRef {
            weights: &self.weights,
            bias: &self.bias,
            multiplier: &self.multiplier,
            shift: &self.shift,
            output: self.output,
        }
    }

    /// All channels with the same multiplier and shift.
    pub fn new(
        rows: usize,
        cols: usize,
        weights: &[i8],
        bias: &[i32],
        (m, s): (i32, i8),
        output: QuantParams,
    ) -> Layer {
        assert_eq!(weights.len(), rows * cols);
        assert_eq!(bias.len(), rows);
        Layer {
            rows,
            cols,
            weights: weights.to_vec(),
            bias: bias.to_vec(),
            multiplier: vec![m; rows],
            shift: vec![s; rows],
            output,
        }
    }
}

/// A quantized network in owned buffers, as the host trainer holds it.
#[derive(Clone, Debug)]
pub struct Net {
    pub inputs: usize,
    pub trunk_widths: Vec<usize>,
    pub value_hidden: usize,
    pub branch_hidden: usize,
    pub sub_actions: Vec<usize>,
    pub input: QuantParams,
    pub trunk: Vec<Layer>,
    pub value: (Layer, Layer),
    pub branches: Vec<(Layer, Layer)>,
    pub head_activations: ActivationWidth,
}

impl Net {
    /// Encodes through the borrowed views, as the trainer will.
    pub fn encode(&self) -> Vec<u8> {
        let trunk: Vec<LayerRef<'_>> = self.trunk.iter().map(Layer::view).collect();
        let branches: Vec<HeadRef<'_>> = self
            .branches
            .iter()
            .map(|(h, o)| HeadRef {
                hidden: h.view(),
                out: o.view(),
            })
            .collect();
        let net = NetworkRef {
            topology: TopologyRef {
                inputs: self.inputs,
                trunk: &self.trunk_widths,
                value_hidden: self.value_hidden,
                branch_hidden: self.branch_hidden,
                sub_actions: &self.sub_actions,
            },
            input: self.input,
            trunk: &trunk,
            value: HeadRef {
                hidden: self.value.0.view(),
                out: self.value.1.view(),
            },
            branches: &branches,
            head_activations: self.head_activations,
        };
        let n = format::encoded_len(&net).unwrap();
        let mut out = vec![0u8; n];
        assert_eq!(format::encode(&net, &mut out), Ok(n));
        out
    }

    /// The same tensors declared as 16x8 heads: i16 hidden activations, whose zero points
    /// are 0 (the scales unchanged).
    pub fn with_i16_heads(mut self) -> Net {
        self.head_activations = ActivationWidth::I16;
        self.value.0.output.zero_point = 0;
        for (h, _) in self.branches.iter_mut() {
            h.output.zero_point = 0;
        }
        self
    }

    /// Every layer, in file order.
    pub fn layers_mut(&mut self) -> Vec<&mut Layer> {
        let mut v: Vec<&mut Layer> = self.trunk.iter_mut().collect();
        v.push(&mut self.value.0);
        v.push(&mut self.value.1);
        for (h, o) in self.branches.iter_mut() {
            v.push(h);
            v.push(o);
        }
        v
    }
}

/// A model on the heap, loaded.
pub fn load(bytes: &[u8]) -> Box<Model> {
    let mut m = Box::new(Model::new());
    m.load_into(bytes).unwrap();
    m
}

/// Re-wraps a payload with a header of `version` and a correct CRC.
pub fn seal(payload: &[u8], version: u16) -> Vec<u8> {
    let mut f = Vec::with_capacity(payload.len() + 14);
    f.extend_from_slice(&format::MAGIC);
    f.extend_from_slice(&version.to_le_bytes());
    f.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    f.extend_from_slice(payload);
    let crc = format::crc32(&f);
    f.extend_from_slice(&crc.to_le_bytes());
    f
}

/// The payload of a well-formed file.
pub fn payload(file: &[u8]) -> &[u8] {
    &file[format::HEADER_LEN..file.len() - format::CRC_LEN]
}

/// A random (but well-scaled) int8 layer; `gain` scales the requantized output's spread
/// (256 for a layer writing i16 activations, 1/256 for one reading them).
fn random_layer(g: &mut Rng, rows: usize, cols: usize, output: QuantParams, gain: f64) -> Layer {
    let weights: Vec<i8> = (0..rows * cols).map(|_| g.int(-127, 127) as i8).collect();
    let bias: Vec<i32> = (0..rows).map(|_| g.int(-1500, 1500) as i32).collect();
    // A product of two uniform int8 values has a standard deviation near 74 * 74; aim the
    // requantized output at a spread of some tens of units.
    let target = gain * 48.0 / ((cols.max(1) as f64).sqrt() * 5476.0);
    let mut multiplier = Vec::with_capacity(rows);
    let mut shift = Vec::with_capacity(rows);
    for _ in 0..rows {
        let real = target * (0.5 + f64::from(g.next_u32() % 1000) / 1000.0);
        let (m, s) = quant::quantize_multiplier(real).unwrap();
        multiplier.push(m);
        shift.push(s as i8);
    }
    Layer {
        rows,
        cols,
        weights,
        bias,
        multiplier,
        shift,
        output,
    }
}

/// A random int8 network of the given topology, from a seed.
pub fn random_int8_net(
    seed: u64,
    inputs: usize,
    trunk: &[usize],
    value_hidden: usize,
    branch_hidden: usize,
    sub_actions: &[usize],
) -> Net {
    random_net(
        seed,
        (inputs, trunk, value_hidden, branch_hidden, sub_actions),
        ActivationWidth::I8,
    )
}

/// A random network with heads of the given activation width (`I16`: the 16x8 heads, whose
/// hidden layers write i16 activations with zero point 0 and spread ~256 times wider).
pub fn random_net(
    seed: u64,
    (inputs, trunk, value_hidden, branch_hidden, sub_actions): (
        usize,
        &[usize],
        usize,
        usize,
        &[usize],
    ),
    heads: ActivationWidth,
) -> Net {
    let mut g = Rng::new(seed);
    let wide = heads == ActivationWidth::I16;
    let (up, down) = if wide {
        (256.0, 1.0 / 256.0)
    } else {
        (1.0, 1.0)
    };
    let head_act = |g: &mut Rng| {
        let p = QuantParams {
            scale: 0.01 + (g.next_u32() % 100) as f32 * 1e-4,
            zero_point: g.int(-128, -100) as i8,
        };
        if wide {
            QuantParams {
                scale: p.scale / 128.0,
                zero_point: 0,
            }
        } else {
            p
        }
    };
    let q_scale = 0.001953125; // 2^-9
    let act = |g: &mut Rng| QuantParams {
        scale: 0.01 + (g.next_u32() % 100) as f32 * 1e-4,
        zero_point: g.int(-128, -100) as i8,
    };
    let input = QuantParams {
        scale: 1.0 / 64.0,
        zero_point: g.int(-5, 5) as i8,
    };
    let mut cols = inputs;
    let mut layers = Vec::new();
    for &w in trunk {
        let out = act(&mut g);
        layers.push(random_layer(&mut g, w, cols, out, 1.0));
        cols = w;
    }
    let out = QuantParams {
        scale: q_scale,
        zero_point: 0,
    };
    let vh = head_act(&mut g);
    let value = (
        random_layer(&mut g, value_hidden, cols, vh, up),
        random_layer(&mut g, 1, value_hidden, out, down),
    );
    let branches = sub_actions
        .iter()
        .map(|&n| {
            let bh = head_act(&mut g);
            (
                random_layer(&mut g, branch_hidden, cols, bh, up),
                random_layer(&mut g, n, branch_hidden, out, down),
            )
        })
        .collect();
    Net {
        inputs,
        trunk_widths: trunk.to_vec(),
        value_hidden,
        branch_hidden,
        sub_actions: sub_actions.to_vec(),
        input,
        trunk: layers,
        value,
        branches,
        head_activations: heads,
    }
}

// ------------------------------------------------------------------------------------------
// Float BDQ and post-training quantization
// ------------------------------------------------------------------------------------------

/// A float linear layer `y = W x + b`, `W` row-major `[rows][cols]`.
#[derive(Clone, Debug)]
pub struct FLayer {
    pub rows: usize,
    pub cols: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
}

impl FLayer {
    pub fn random(g: &mut Rng, rows: usize, cols: usize) -> FLayer {
        // Uniform He-style initialisation keeps activations of similar size through depth.
        let a = (6.0 / cols as f32).sqrt();
        FLayer {
            rows,
            cols,
            w: (0..rows * cols).map(|_| g.signed_unit_f32() * a).collect(),
            b: (0..rows).map(|_| g.signed_unit_f32() * 0.1).collect(),
        }
    }

    pub fn apply(&self, x: &[f32], relu: bool) -> Vec<f32> {
        self.w
            .chunks_exact(self.cols)
            .zip(&self.b)
            .map(|(row, &b)| {
                let y = row.iter().zip(x).map(|(w, x)| w * x).sum::<f32>() + b;
                if relu {
                    y.max(0.0)
                } else {
                    y
                }
            })
            .collect()
    }
}

/// A float branching dueling Q-network (eq. 13).
#[derive(Clone, Debug)]
pub struct FNet {
    pub inputs: usize,
    pub trunk: Vec<FLayer>,
    pub value: (FLayer, FLayer),
    pub branches: Vec<(FLayer, FLayer)>,
}

/// Everything a float forward pass computes: the activations (for calibration) and Q.
pub struct FOut {
    pub trunk: Vec<Vec<f32>>,
    pub value_hidden: Vec<f32>,
    pub value: f32,
    pub branch_hidden: Vec<Vec<f32>>,
    pub advantages: Vec<Vec<f32>>,
    pub q: Vec<Vec<f32>>,
}

impl FNet {
    pub fn random(
        seed: u64,
        inputs: usize,
        trunk: &[usize],
        hidden: usize,
        sub_actions: &[usize],
    ) -> FNet {
        let mut g = Rng::new(seed);
        let mut cols = inputs;
        let mut layers = Vec::new();
        for &w in trunk {
            layers.push(FLayer::random(&mut g, w, cols));
            cols = w;
        }
        let value = (
            FLayer::random(&mut g, hidden, cols),
            FLayer::random(&mut g, 1, hidden),
        );
        let branches = sub_actions
            .iter()
            .map(|&n| {
                (
                    FLayer::random(&mut g, hidden, cols),
                    FLayer::random(&mut g, n, hidden),
                )
            })
            .collect();
        FNet {
            inputs,
            trunk: layers,
            value,
            branches,
        }
    }

    /// The reference forward pass, plain f32 loops.
    pub fn forward(&self, x: &[f32]) -> FOut {
        let mut trunk = Vec::new();
        let mut h = x.to_vec();
        for l in &self.trunk {
            h = l.apply(&h, true);
            trunk.push(h.clone());
        }
        let value_hidden = self.value.0.apply(&h, true);
        let value = self.value.1.apply(&value_hidden, false)[0];
        let mut branch_hidden = Vec::new();
        let mut advantages = Vec::new();
        let mut q = Vec::new();
        for (hl, ol) in &self.branches {
            let bh = hl.apply(&h, true);
            let a = ol.apply(&bh, false);
            let mean = a.iter().sum::<f32>() / a.len() as f32;
            q.push(a.iter().map(|&a| value + a - mean).collect());
            branch_hidden.push(bh);
            advantages.push(a);
        }
        FOut {
            trunk,
            value_hidden,
            value,
            branch_hidden,
            advantages,
            q,
        }
    }
}

/// `argmax`, lowest index on ties.
pub fn argmax<T: PartialOrd + Copy>(v: &[T]) -> usize {
    let mut best = 0;
    for (i, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = i;
        }
    }
    best
}

fn quantize_layer(l: &FLayer, lq: &ptq::LayerQuant) -> Layer {
    let mut q = Layer {
        rows: l.rows,
        cols: l.cols,
        weights: vec![0i8; l.rows * l.cols],
        bias: vec![0i32; l.rows],
        multiplier: vec![0i32; l.rows],
        shift: vec![0i8; l.rows],
        output: lq.output,
    };
    let mut scales = vec![0f32; l.rows];
    ptq::quantize_layer(
        lq,
        &l.w,
        &l.b,
        ptq::LayerBuffers {
            weights: &mut q.weights,
            bias: &mut q.bias,
            multiplier: &mut q.multiplier,
            shift: &mut q.shift,
            weight_scales: &mut scales,
        },
    )
    .unwrap();
    q
}

/// Post-training quantization of a float BDQ calibrated on `states`, with the library's
/// recipe (`robocluster_firmware::ptq`, which the host exporter uses too), with heads of
/// activation width `heads`.
pub fn quantize_fnet(f: &FNet, states: &[Vec<f32>], heads: ActivationWidth) -> Net {
    let mut cal = ptq::Calibration::new();
    for s in states {
        cal.observe_input(s);
        let o = f.forward(s);
        let mut k = 0;
        for t in &o.trunk {
            cal.observe_layer(k, t);
            k += 1;
        }
        cal.observe_layer(k, &o.value_hidden);
        cal.observe_layer(k + 1, &[o.value]);
        k += 2;
        for (h, a) in o.branch_hidden.iter().zip(&o.advantages) {
            cal.observe_layer(k, h);
            cal.observe_layer(k + 1, a);
            k += 2;
        }
    }
    let trunk_widths: Vec<usize> = f.trunk.iter().map(|l| l.rows).collect();
    let sub_actions: Vec<usize> = f.branches.iter().map(|(_, o)| o.rows).collect();
    let topology = Topology::new(
        f.inputs,
        &trunk_widths,
        f.value.0.rows,
        f.branches[0].0.rows,
        &sub_actions,
    )
    .unwrap();
    let plan = cal.plan(&topology, heads).unwrap();
    let mut lq = plan.layers().iter();
    let mut next = |l: &FLayer| quantize_layer(l, lq.next().unwrap());
    let trunk = f.trunk.iter().map(&mut next).collect();
    let value = (next(&f.value.0), next(&f.value.1));
    let branches = f.branches.iter().map(|(h, o)| (next(h), next(o))).collect();
    Net {
        inputs: f.inputs,
        trunk_widths,
        value_hidden: f.value.0.rows,
        branch_hidden: f.branches[0].0.rows,
        sub_actions,
        input: plan.input(),
        trunk,
        value,
        branches,
        head_activations: heads,
    }
}

// ------------------------------------------------------------------------------------------
// The tiny hand-worked network
// ------------------------------------------------------------------------------------------

pub const HALF: (i32, i8) = (1 << 30, 0); // 0.5
pub const QUARTER: (i32, i8) = (1 << 30, -1); // 0.25
pub const ONE: (i32, i8) = (1 << 30, 1); // 1.0
pub const RELU: QuantParams = QuantParams {
    scale: 0.25,
    zero_point: -128,
};
pub const Q: QuantParams = QuantParams {
    scale: 0.25,
    zero_point: 0,
};

/// The hand-worked network of `tests/hand_worked.rs` (the expected values are there). Biases are the raw file biases; the input zero point is 1.
pub fn tiny() -> Net {
    Net {
        inputs: 3,
        trunk_widths: vec![4],
        value_hidden: 2,
        branch_hidden: 2,
        sub_actions: vec![3, 2],
        input: QuantParams {
            scale: 0.5,
            zero_point: 1,
        },
        trunk: vec![Layer::new(
            4,
            3,
            &[1, 2, 3, -1, 0, 1, 2, -2, 0, 0, 1, -1],
            &[10, 0, -5, 3],
            HALF,
            RELU,
        )],
        value: (
            Layer::new(2, 4, &[1, 0, 1, 0, 0, 1, 0, -1], &[0, 5], ONE, RELU),
            Layer::new(1, 2, &[2, -1], &[3], ONE, Q),
        ),
        branches: vec![
            (
                Layer::new(2, 4, &[0, 1, 1, 1, 1, -1, 0, 0], &[0, 0], HALF, RELU),
                Layer::new(3, 2, &[1, 1, 2, 0, 0, -1], &[0, 1, 10], ONE, Q),
            ),
            (
                Layer::new(2, 4, &[1, 1, 1, 1, -1, -1, -1, -1], &[0, 0], QUARTER, RELU),
                Layer::new(2, 2, &[1, 0, 2, 5], &[-9, -8], HALF, Q),
            ),
        ],
        head_activations: ActivationWidth::I8,
    }
}

// ------------------------------------------------------------------------------------------
// Digests of decisions (the cross-target tests' literals)
// ------------------------------------------------------------------------------------------

/// The firmware's FNV-1a 64 ([`robocluster_firmware::report::Fnv`]) over decisions.
pub struct Digest(pub robocluster_firmware::report::Fnv);

impl Digest {
    pub fn new() -> Self {
        Digest(robocluster_firmware::report::Fnv::new())
    }
    pub fn value(&self) -> u64 {
        self.0.value()
    }
    pub fn bytes(&mut self, b: &[u8]) {
        self.0.eat(b);
    }
    /// The integers of a decision: V, every Q-value, the argmax of every branch.
    pub fn decision(&mut self, d: &Decision) {
        self.bytes(&d.value().to_le_bytes());
        for k in 0..d.branches() {
            for &q in d.q_values(k).unwrap() {
                self.bytes(&q.to_le_bytes());
            }
        }
        self.indices(d);
    }
    /// [`Digest::decision`] with the dequantized values beside the integers.
    pub fn decision_and_reals(&mut self, d: &Decision) {
        self.bytes(&d.value().to_le_bytes());
        self.bytes(&d.value_f32().to_bits().to_le_bytes());
        for k in 0..d.branches() {
            for &q in d.q_values(k).unwrap() {
                self.bytes(&q.to_le_bytes());
            }
            for f in d.q_values_f32(k) {
                self.bytes(&f.to_bits().to_le_bytes());
            }
        }
        self.indices(d);
    }
    fn indices(&mut self, d: &Decision) {
        for &i in d.indices() {
            self.bytes(&(i as u32).to_le_bytes());
        }
    }
}
