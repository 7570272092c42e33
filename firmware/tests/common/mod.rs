//! Helpers of the firmware's integration tests: owned networks (the firmware's
//! `format::owned`, what the host trainer holds) built from seeds, the seeded generator
//! (shared's `rng::Rng`, re-exported), a float BDQ with its reference forward pass and a
//! post-training quantizer built on `robocluster_firmware::quant` (a worked example of
//! the exporter).
#![allow(dead_code)]

pub use owned::{Head, Layer, Network as Net, Role, Shape};
use robocluster_firmware::format::{self, owned};
use robocluster_firmware::ptq;
use robocluster_firmware::quant::{self, ActivationWidth, QuantParams};
use robocluster_firmware::{Decision, Model};
pub use robocluster_shared::rng::Rng;

/// A `rows x cols` layer whose channels all have the multiplier and shift `(m, s)`.
pub fn layer(
    rows: usize,
    cols: usize,
    weights: &[i8],
    bias: &[i32],
    requant: (i32, i8),
    output: QuantParams,
) -> Layer {
    assert_eq!(weights.len(), rows * cols);
    assert_eq!(bias.len(), rows);
    Layer::uniform(weights.to_vec(), bias.to_vec(), requant, output)
}

/// The same tensors declared as 16x8 heads: i16 hidden activations, whose zero points are 0
/// (the scales unchanged).
pub fn with_i16_heads(mut net: Net) -> Net {
    net.head_activations = ActivationWidth::I16;
    net.value.hidden.output.zero_point = 0;
    for h in net.branches.iter_mut() {
        h.hidden.output.zero_point = 0;
    }
    net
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
    let out = QuantParams {
        scale: q_scale,
        zero_point: 0,
    };
    let shape = Shape::new(inputs, trunk, value_hidden, branch_hidden, sub_actions);
    let built = Net::build(shape, input, heads, |s| {
        let layer = match s.role {
            Role::Trunk => {
                let a = act(&mut g);
                random_layer(&mut g, s.rows, s.cols, a, 1.0)
            }
            Role::HeadHidden => {
                let a = head_act(&mut g);
                random_layer(&mut g, s.rows, s.cols, a, up)
            }
            Role::HeadOut => random_layer(&mut g, s.rows, s.cols, out, down),
        };
        Ok::<_, ()>(layer)
    });
    built.unwrap()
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
        ptq::dense_f32(&self.w, &self.b, self.cols, x, relu).collect()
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
    let mut q = Layer::zeroed(l.rows, l.cols, lq.output);
    let mut scales = vec![0f32; l.rows];
    ptq::quantize_layer(lq, &l.w, &l.b, q.buffers(&mut scales)).unwrap();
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
    let (vh, bh) = (f.value.0.rows, f.branches[0].0.rows);
    let shape = Shape::new(f.inputs, &trunk_widths, vh, bh, &sub_actions);
    let plan = cal.plan(&shape.topology().unwrap(), heads).unwrap();
    let mut floats = f
        .trunk
        .iter()
        .chain([&f.value.0, &f.value.1])
        .chain(f.branches.iter().flat_map(|(h, o)| [h, o]));
    let mut lq = plan.layers().iter();
    Net::build(shape, plan.input(), heads, |_| {
        Ok::<_, ()>(quantize_layer(
            floats.next().ok_or(())?,
            lq.next().ok_or(())?,
        ))
    })
    .unwrap()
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
        shape: Shape::new(3, &[4], 2, 2, &[3, 2]),
        input: QuantParams {
            scale: 0.5,
            zero_point: 1,
        },
        trunk: vec![layer(
            4,
            3,
            &[1, 2, 3, -1, 0, 1, 2, -2, 0, 0, 1, -1],
            &[10, 0, -5, 3],
            HALF,
            RELU,
        )],
        value: Head {
            hidden: layer(2, 4, &[1, 0, 1, 0, 0, 1, 0, -1], &[0, 5], ONE, RELU),
            out: layer(1, 2, &[2, -1], &[3], ONE, Q),
        },
        branches: vec![
            Head {
                hidden: layer(2, 4, &[0, 1, 1, 1, 1, -1, 0, 0], &[0, 0], HALF, RELU),
                out: layer(3, 2, &[1, 1, 2, 0, 0, -1], &[0, 1, 10], ONE, Q),
            },
            Head {
                hidden: layer(2, 4, &[1, 1, 1, 1, -1, -1, -1, -1], &[0, 0], QUARTER, RELU),
                out: layer(2, 2, &[1, 0, 2, 5], &[-9, -8], HALF, Q),
            },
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
