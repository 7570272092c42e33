//! Owned networks (cargo feature `alloc`, off by default: the firmware itself holds its model
//! in fixed buffers and never allocates): an int8 network in `Vec`s, as the host trainer's
//! exporter, the tests, the fuzz targets and the harness hold it.
//!
//! [`Network::build`] builds one layer after the other in file order from a closure (what
//! each caller draws or quantizes for a layer is its own); [`Network::encode`] writes it
//! through the borrowed views of [`super`] ([`NetworkRef`]); [`Network::decode`] reads a valid
//! file back into owned buffers, so that `decode(encode(n)) == n` and `encode(decode(f)) == f`.
//!
//! Nothing is checked when building or encoding, so that tests can write broken files;
//! [`super::check`] (or [`Shape::topology`] for the shape alone) checks.

use alloc::vec;
use alloc::vec::Vec;

use super::{
    decode, encode, encoded_len, layer_shapes, validate, wire_channels, FormatError, HeadRef,
    LayerKind, LayerRef, LayerWire, NetworkRef, Topology, TopologyRef,
};
use crate::ptq::LayerBuffers;
use crate::quant::{ActivationWidth, QuantParams};

/// The shape a network declares in its file (the payload's topology), owned. Not checked
/// against the capacities nor the tensors: [`Shape::topology`] checks it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Shape {
    /// Length of the input vector.
    pub inputs: usize,
    /// Widths of the trunk layers.
    pub trunk: Vec<usize>,
    /// Hidden width of the value head.
    pub value_hidden: usize,
    /// Hidden width of every branch.
    pub branch_hidden: usize,
    /// Sub-actions of each branch.
    pub sub_actions: Vec<usize>,
}

/// Where a layer sits in the network.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Role {
    /// A trunk layer (ReLU, `i8` output).
    Trunk,
    /// A head's hidden layer (ReLU, the network's `head_activations`).
    HeadHidden,
    /// A head's output layer (`i32` on the shared Q scale).
    HeadOut,
}

/// One layer as [`Network::build`] asks for it: its index in file order, its size, its role.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LayerSpec {
    /// Index in file order (trunk, value hidden, value out, then hidden and out of each
    /// branch).
    pub index: usize,
    /// Output channels.
    pub rows: usize,
    /// Inputs.
    pub cols: usize,
    /// Where it sits.
    pub role: Role,
}

impl Shape {
    /// A shape from its dimensions.
    pub fn new(
        inputs: usize,
        trunk: &[usize],
        value_hidden: usize,
        branch_hidden: usize,
        sub_actions: &[usize],
    ) -> Shape {
        Shape {
            inputs,
            trunk: trunk.to_vec(),
            value_hidden,
            branch_hidden,
            sub_actions: sub_actions.to_vec(),
        }
    }

    /// The borrowed view the encoder writes.
    pub fn view(&self) -> TopologyRef<'_> {
        TopologyRef {
            inputs: self.inputs,
            trunk: &self.trunk,
            value_hidden: self.value_hidden,
            branch_hidden: self.branch_hidden,
            sub_actions: &self.sub_actions,
        }
    }

    /// The shape checked against the firmware's capacities ([`Topology::new`]).
    pub fn topology(&self) -> Result<Topology, FormatError> {
        Topology::new(
            self.inputs,
            &self.trunk,
            self.value_hidden,
            self.branch_hidden,
            &self.sub_actions,
        )
    }

    /// Every layer in file order, with its size and role.
    pub fn layers(&self) -> impl Iterator<Item = LayerSpec> + '_ {
        let trunk = self.trunk.len();
        layer_shapes(
            self.inputs,
            &self.trunk,
            self.value_hidden,
            self.branch_hidden,
            &self.sub_actions,
        )
        .enumerate()
        .map(move |(index, s)| LayerSpec {
            index,
            rows: s.rows,
            cols: s.cols,
            role: match s.kind {
                _ if index < trunk => Role::Trunk,
                LayerKind::Hidden => Role::HeadHidden,
                LayerKind::Output => Role::HeadOut,
            },
        })
    }
}

/// One quantized fully connected layer in owned buffers (the fields of [`LayerRef`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Layer {
    /// `rows * cols` int8 weights, row-major `[out][in]`.
    pub weights: Vec<i8>,
    /// Per-channel int32 biases.
    pub bias: Vec<i32>,
    /// Per-channel Q31 multipliers.
    pub multiplier: Vec<i32>,
    /// Per-channel shifts.
    pub shift: Vec<i8>,
    /// Scale and zero point of the layer's output.
    pub output: QuantParams,
}

impl Layer {
    /// A `rows x cols` layer of zeros (weights, biases, multipliers, shifts), to be filled.
    pub fn zeroed(rows: usize, cols: usize, output: QuantParams) -> Layer {
        Layer {
            weights: vec![0; rows.saturating_mul(cols)],
            bias: vec![0; rows],
            multiplier: vec![0; rows],
            shift: vec![0; rows],
            output,
        }
    }

    /// A layer whose every channel has the same multiplier and shift `(m, s)`; one channel per
    /// bias.
    pub fn uniform(
        weights: Vec<i8>,
        bias: Vec<i32>,
        (m, s): (i32, i8),
        output: QuantParams,
    ) -> Layer {
        let rows = bias.len();
        Layer {
            weights,
            bias,
            multiplier: vec![m; rows],
            shift: vec![s; rows],
            output,
        }
    }

    /// The borrowed view the encoder writes.
    pub fn view(&self) -> LayerRef<'_> {
        LayerRef {
            weights: &self.weights,
            bias: &self.bias,
            multiplier: &self.multiplier,
            shift: &self.shift,
            output: self.output,
        }
    }

    /// The layer's buffers for [`crate::ptq::quantize_layer`] or [`crate::ptq::finish_layer`],
    /// with `weight_scales` (one per channel, not part of the file) beside them.
    pub fn buffers<'a>(&'a mut self, weight_scales: &'a mut [f32]) -> LayerBuffers<'a> {
        LayerBuffers {
            weights: &mut self.weights,
            bias: &mut self.bias,
            multiplier: &mut self.multiplier,
            shift: &mut self.shift,
            weight_scales,
        }
    }

    /// The layer of a decoded file (its lengths already checked).
    fn of_wire(l: &LayerWire<'_>) -> Layer {
        let mut layer = Layer {
            weights: l.weights.iter().map(|&w| i8::from_le_bytes([w])).collect(),
            bias: Vec::with_capacity(l.shift.len()),
            multiplier: Vec::with_capacity(l.shift.len()),
            shift: Vec::with_capacity(l.shift.len()),
            output: l.output,
        };
        for (b, m, s) in wire_channels(l) {
            layer.bias.push(b);
            layer.multiplier.push(m);
            layer.shift.push(s);
        }
        layer
    }
}

/// A dueling head in owned buffers: the hidden layer, then the output layer.
#[derive(Clone, Debug, PartialEq)]
pub struct Head {
    /// `hidden x trunk_out`, ReLU.
    pub hidden: Layer,
    /// `n x hidden` (n = 1 for the value), on the Q scale.
    pub out: Layer,
}

impl Head {
    /// The borrowed view the encoder writes.
    pub fn view(&self) -> HeadRef<'_> {
        HeadRef {
            hidden: self.hidden.view(),
            out: self.out.view(),
        }
    }
}

/// A whole int8 network in owned buffers: what [`encode`](Network::encode) writes.
#[derive(Clone, Debug, PartialEq)]
pub struct Network {
    /// The shape the file declares.
    pub shape: Shape,
    /// Quantization of the `f32` input vector.
    pub input: QuantParams,
    /// The trunk layers, input side first.
    pub trunk: Vec<Layer>,
    /// The value stream.
    pub value: Head,
    /// One advantage stream per action dimension.
    pub branches: Vec<Head>,
    /// Width of the heads' hidden activations.
    pub head_activations: ActivationWidth,
}

impl Network {
    /// The network of `shape` whose layers `layer` makes, called once per layer in file order
    /// ([`Shape::layers`]); the first error it returns ends the build.
    pub fn build<E>(
        shape: Shape,
        input: QuantParams,
        head_activations: ActivationWidth,
        mut layer: impl FnMut(LayerSpec) -> Result<Layer, E>,
    ) -> Result<Network, E> {
        let mut trunk = Vec::with_capacity(shape.trunk.len());
        let mut heads = Vec::with_capacity(1 + shape.sub_actions.len());
        let mut hidden = None;
        for spec in shape.layers() {
            let l = layer(spec)?;
            match (spec.role, hidden.take()) {
                (Role::Trunk, _) => trunk.push(l),
                (Role::HeadHidden, _) => hidden = Some(l),
                (Role::HeadOut, Some(h)) => heads.push(Head { hidden: h, out: l }),
                // `Shape::layers` gives every head's hidden layer before its output layer.
                (Role::HeadOut, None) => {}
            }
        }
        let mut heads = heads.into_iter();
        // `Shape::layers` always gives the value head; an empty one stands in otherwise.
        let value = heads.next().unwrap_or_else(|| Head {
            hidden: Layer::zeroed(0, 0, input),
            out: Layer::zeroed(0, 0, input),
        });
        Ok(Network {
            shape,
            input,
            trunk,
            value,
            branches: heads.collect(),
            head_activations,
        })
    }

    /// The network whose layers, in file order, are `layers`: the first `shape.trunk.len()`
    /// are the trunk, then hidden and output layer of the value head and of every branch.
    /// [`FormatError::Inconsistent`] if their number is not the shape's.
    pub fn from_layers(
        shape: Shape,
        input: QuantParams,
        head_activations: ActivationWidth,
        layers: Vec<Layer>,
    ) -> Result<Network, FormatError> {
        let expected = shape.layers().count();
        if layers.len() != expected {
            return Err(FormatError::Inconsistent);
        }
        let mut layers = layers.into_iter();
        Network::build(shape, input, head_activations, |_| {
            layers.next().ok_or(FormatError::Inconsistent)
        })
    }

    /// Every layer, in file order.
    pub fn layers(&self) -> impl Iterator<Item = &Layer> + '_ {
        self.trunk
            .iter()
            .chain([&self.value.hidden, &self.value.out])
            .chain(self.branches.iter().flat_map(|h| [&h.hidden, &h.out]))
    }

    /// Every layer, in file order, to edit.
    pub fn layers_mut(&mut self) -> impl Iterator<Item = &mut Layer> + '_ {
        let value = [&mut self.value.hidden, &mut self.value.out];
        self.trunk.iter_mut().chain(value).chain(
            self.branches
                .iter_mut()
                .flat_map(|h| [&mut h.hidden, &mut h.out]),
        )
    }

    /// Runs `f` on the borrowed view of the network (what [`super::encode`] writes).
    pub fn with_view<R>(&self, f: impl FnOnce(&NetworkRef<'_>) -> R) -> R {
        let trunk: Vec<LayerRef<'_>> = self.trunk.iter().map(Layer::view).collect();
        let branches: Vec<HeadRef<'_>> = self.branches.iter().map(Head::view).collect();
        f(&NetworkRef {
            topology: self.shape.view(),
            input: self.input,
            trunk: &trunk,
            value: self.value.view(),
            branches: &branches,
            head_activations: self.head_activations,
        })
    }

    /// The weight file (the current [`super::VERSION`]), unchecked: run [`super::check`] on it
    /// to know whether the firmware loads it.
    pub fn encode(&self) -> Result<Vec<u8>, FormatError> {
        self.with_view(|net| {
            let mut out = vec![0u8; encoded_len(net)?];
            let n = encode(net, &mut out)?;
            out.truncate(n);
            Ok(out)
        })
    }

    /// Reads a weight file back into owned buffers, after every check of the loader
    /// ([`super::check`]); a version 1 file reads as `i8` heads.
    pub fn decode(bytes: &[u8]) -> Result<Network, FormatError> {
        let wire = decode(bytes)?;
        let plan = validate(&wire)?;
        let t = plan.topology;
        let shape = Shape::new(
            t.inputs(),
            t.trunk(),
            t.value_hidden(),
            t.branch_hidden(),
            t.sub_actions(),
        );
        let layers = wire.layers().map(Layer::of_wire).collect();
        Network::from_layers(shape, wire.input, wire.head_activations, layers)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::format::check;
    use crate::quant::quantize_multiplier;
    use crate::Model;
    use robocluster_shared::rng::Rng;

    /// A random valid network of `shape` (the recipe of the firmware's tests, in short).
    fn random(seed: u64, shape: Shape, heads: ActivationWidth) -> Network {
        let mut g = Rng::new(seed);
        let wide = heads == ActivationWidth::I16;
        let act = |g: &mut Rng, head: bool| QuantParams {
            scale: 0.01 + (g.next_u32() % 100) as f32 * 1e-4,
            zero_point: if head && wide {
                0
            } else {
                g.int(-128, 0) as i8
            },
        };
        let q = QuantParams {
            scale: 1.0 / 512.0,
            zero_point: 0,
        };
        let input = QuantParams {
            scale: 1.0 / 64.0,
            zero_point: g.int(-5, 5) as i8,
        };
        Network::build(shape, input, heads, |s| {
            let output = match s.role {
                Role::Trunk => act(&mut g, false),
                Role::HeadHidden => act(&mut g, true),
                Role::HeadOut => q,
            };
            let gain = match (wide, s.role) {
                (true, Role::HeadHidden) => 256.0,
                (true, Role::HeadOut) => 1.0 / 256.0,
                _ => 1.0,
            };
            let real = gain * 48.0 / ((s.cols as f64).sqrt() * 5476.0);
            let (m, sh) = quantize_multiplier(real).map_err(|_| FormatError::Encode)?;
            let weights = (0..s.rows * s.cols)
                .map(|_| g.int(-127, 127) as i8)
                .collect();
            let bias = (0..s.rows).map(|_| g.int(-1500, 1500) as i32).collect();
            Ok::<_, FormatError>(Layer::uniform(weights, bias, (m, sh as i8), output))
        })
        .unwrap()
    }

    #[test]
    fn build_calls_the_layers_in_file_order() {
        let shape = Shape::new(3, &[4, 5], 2, 6, &[3, 1]);
        let mut seen = Vec::new();
        let q = QuantParams {
            scale: 1.0,
            zero_point: 0,
        };
        let n = Network::build(shape.clone(), q, ActivationWidth::I8, |s| {
            seen.push((s.index, s.rows, s.cols, s.role));
            Ok::<_, ()>(Layer::zeroed(s.rows, s.cols, q))
        })
        .unwrap();
        use Role::*;
        assert_eq!(
            seen,
            [
                (0, 4, 3, Trunk),
                (1, 5, 4, Trunk),
                (2, 2, 5, HeadHidden),
                (3, 1, 2, HeadOut),
                (4, 6, 5, HeadHidden),
                (5, 3, 6, HeadOut),
                (6, 6, 5, HeadHidden),
                (7, 1, 6, HeadOut),
            ]
        );
        assert_eq!(n.trunk.len(), 2);
        assert_eq!(n.branches.len(), 2);
        assert_eq!(n.branches[0].out.bias.len(), 3);
        assert_eq!(n.value.hidden.weights.len(), 2 * 5);
        let rows: Vec<usize> = n.layers().map(|l| l.bias.len()).collect();
        assert_eq!(rows, [4, 5, 2, 1, 6, 3, 6, 1]);
        // The first error ends the build.
        let mut calls = 0;
        let r = Network::build(shape, q, ActivationWidth::I8, |s| {
            calls += 1;
            if s.index == 2 {
                Err(s.role)
            } else {
                Ok(Layer::zeroed(s.rows, s.cols, q))
            }
        });
        assert_eq!((r.map(|_| ()), calls), (Err(Role::HeadHidden), 3));
    }

    #[test]
    fn built_files_parse_and_round_trip_byte_for_byte() {
        let shapes = [
            (Shape::new(3, &[4], 2, 2, &[3, 2]), ActivationWidth::I8),
            (Shape::new(5, &[], 3, 2, &[4]), ActivationWidth::I16),
            (
                Shape::new(17, &[20, 9, 33], 5, 6, &[2, 16, 1]),
                ActivationWidth::I8,
            ),
            (
                Shape::new(43, &[16], 8, 8, &[9, 9, 7, 7, 7, 7, 6]),
                ActivationWidth::I16,
            ),
        ];
        for (k, (shape, heads)) in shapes.into_iter().enumerate() {
            let net = random(k as u64, shape.clone(), heads);
            let file = net.encode().unwrap();
            let topology = check(&file).unwrap();
            assert_eq!(Ok(topology), shape.topology());
            let mut model = alloc::boxed::Box::new(Model::new());
            model.load_into(&file).unwrap();
            assert_eq!(model.head_activations(), heads);
            let back = Network::decode(&file).unwrap();
            assert_eq!(back, net);
            assert_eq!(back.encode().unwrap(), file);
        }
    }

    #[test]
    fn from_layers_splits_in_file_order_and_counts() {
        let net = random(9, Shape::new(3, &[4], 2, 2, &[3, 2]), ActivationWidth::I8);
        let layers: Vec<Layer> = net.layers().cloned().collect();
        let again = Network::from_layers(
            net.shape.clone(),
            net.input,
            net.head_activations,
            layers.clone(),
        );
        assert_eq!(again.as_ref(), Ok(&net));
        let short = layers[..layers.len() - 1].to_vec();
        let r = Network::from_layers(net.shape.clone(), net.input, net.head_activations, short);
        assert_eq!(r, Err(FormatError::Inconsistent));
    }

    #[test]
    fn decode_refuses_what_check_refuses() {
        let mut net = random(3, Shape::new(3, &[4], 2, 2, &[3, 2]), ActivationWidth::I8);
        net.trunk[0].multiplier[1] = 5;
        let file = net.encode().unwrap();
        assert_eq!(
            check(&file).map(|_| ()),
            Err(FormatError::InvalidMultiplier)
        );
        assert_eq!(Network::decode(&file), Err(FormatError::InvalidMultiplier));
        assert_eq!(Network::decode(&file[..10]), Err(FormatError::Truncated));
    }
}
