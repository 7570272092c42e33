//! A tiny network (3 inputs, a trunk of 4, heads of 2, branches of 3 and 2 sub-actions) whose
//! every int8 activation and int32 Q-value was worked out by hand, including the rounding
//! cases: ties of the doubling high multiply (toward +inf), ties of the rounding shift (away
//! from zero), the double rounding of a 0.25 multiplier, the ReLU clamp, the folding of a
//! non-zero input zero point, and the rounding of the mean of eq. 13. The same network with
//! 16x8 heads (i16 hidden activations, zero point 0) is worked out too.

mod common;

use common::{layer, load, tiny, with_i16_heads, Head, HALF, ONE, Q, RELU};
use robocluster_firmware::format;
use robocluster_firmware::quant::ActivationWidth;
use robocluster_firmware::{ForwardError, Scratch, Topology};

#[test]
fn tiny_network_by_hand() {
    let file = tiny().encode().unwrap();
    let t = format::check(&file).unwrap();
    assert_eq!(t, Topology::new(3, &[4], 2, 2, &[3, 2]).unwrap());
    let model = load(&file);
    assert_eq!(model.topology(), &t);
    let mut s = Scratch::new();

    // State [1, -2, 3] at scale 0.5, zero point 1 -> x_q = [3, -3, 7], x_q - z = [2, -4, 6].
    // Trunk (x 0.5, z_out -128):
    //   10 + 2 - 8 + 18 = 22 -> 11 -> -117;   0 - 2 + 0 + 6 = 4 -> 2 -> -126
    //   -5 + 4 + 8 + 0 = 7 -> 3.5 -> 4 (tie toward +inf) -> -124
    //   3 + 0 - 4 - 6 = -7 -> -3.5 -> -3 (tie toward +inf) -> -131 -> ReLU clamp -128
    //   features - z = [11, 2, 4, 0]
    // Value hidden (x 1): 11 + 4 = 15; 5 + 2 - 0 = 7.  V = 3 + 2*15 - 7 = 26.
    // Branch 0 hidden (x 0.5): 2 + 4 + 0 = 6 -> 3;  11 - 2 = 9 -> 4.5 -> 5.
    //   A_0 = [3 + 5, 1 + 2*3, 10 - 5] = [8, 7, 5]; mean 20/3 = 6.67 -> 7.
    //   Q_0 = 26 + A_0 - 7 = [27, 26, 24] -> argmax 0.
    // Branch 1 hidden (x 0.25 = high mul by 0.5, then shift 1):
    //   17 -> 8.5 -> 9 -> 4.5 -> 5 (double rounding: the real 4.25 gives 5);  -17 -> ReLU 0.
    //   A_1 = [(5 - 9) x 0.5, (10 - 8) x 0.5] = [-2, 1]; mean -1/2 -> -1 (away from zero).
    //   Q_1 = 26 + A_1 + 1 = [25, 28] -> argmax 1.
    let d = model.forward(&[1.0, -2.0, 3.0], &mut s).unwrap();
    assert_eq!(d.branches(), 2);
    assert_eq!(d.value(), 26);
    assert_eq!(d.q_values(0), Some(&[27, 26, 24][..]));
    assert_eq!(d.q_values(1), Some(&[25, 28][..]));
    assert_eq!(d.q_values(2), None);
    assert_eq!(d.indices(), &[0, 1]);
    // Dequantized on q_scale 0.25.
    assert_eq!(d.q_scale(), 0.25);
    assert_eq!(d.value_f32(), 6.5);
    assert_eq!(d.q_values_f32(0).collect::<Vec<_>>(), [6.75, 6.5, 6.0]);
    assert_eq!(d.q_values_f32(1).collect::<Vec<_>>(), [6.25, 7.0]);
    // Two branches are not the auction's action grid.
    assert!(!t.fits_action_grid());
    assert!(d.action().is_err());
    assert_eq!(d.action_indices(), None);

    // The same through the quantized entry point.
    assert_eq!(model.forward_quantized(&[3, -3, 7], &mut s), Ok(d));

    // The real zero state (x_q = z): only the biases.
    // Trunk: 10 -> 5; 0; -5 -> -2.5 -> -2 -> ReLU 0; 3 -> 1.5 -> 2.  features - z = [5, 0, 0, 2]
    // Value: [5, 3], V = 3 + 10 - 3 = 10.
    // Branch 0: [2 -> 1, 5 -> 2.5 -> 3]; A_0 = [4, 3, 7]; mean 14/3 -> 5; Q_0 = [9, 8, 12].
    // Branch 1: [7 -> 3.5 -> 4 -> 2, -7 -> ReLU 0]; A_1 = [-7 -> -3.5 -> -3, -4 -> -2];
    //   mean -5/2 = -2.5 -> -3; Q_1 = 10 + A_1 + 3 = [10, 11].
    let z = model.forward_quantized(&[1, 1, 1], &mut s).unwrap();
    assert_eq!(z.value(), 10);
    assert_eq!(z.q_values(0), Some(&[9, 8, 12][..]));
    assert_eq!(z.q_values(1), Some(&[10, 11][..]));
    assert_eq!(z.indices(), &[2, 1]);
    assert_eq!(model.forward(&[0.0, 0.0, 0.0], &mut s), Ok(z));
}

#[test]
fn tiny_16x8_network_by_hand() {
    // The value head's first bias raised from 0 to 300, so that its hidden unit leaves the
    // int8 range: features - z = [11, 2, 4, 0] as above, value hidden 11 + 4 + 300 = 315.
    let mut net = tiny();
    net.value.hidden.bias[0] = 300;
    // int8 heads: the code clamps at 127, i.e. 255 above the zero point -128:
    //   V = 3 + 2 * 255 - 7 = 506; Q_0 = 506 + [8, 7, 5] - 7; Q_1 = 506 + [-2, 1] + 1.
    let d8 = load(&net.encode().unwrap())
        .forward(&[1.0, -2.0, 3.0], &mut Scratch::new())
        .unwrap();
    assert_eq!(d8.value(), 506);
    assert_eq!(d8.q_values(0), Some(&[507, 506, 504][..]));
    assert_eq!(d8.q_values(1), Some(&[505, 508][..]));

    // 16x8 heads: the heads' hidden layers write i16 with zero point 0 (the same scales), and
    // their output layers read them with no zero point to fold. Every hidden value is the
    // same integer as above except the one that no longer clamps:
    //   value hidden [315, 7]; V = 3 + 2 * 315 - 7 = 626.
    //   branch 0 hidden [3, 5]: A_0 = [8, 7, 5], mean 7, Q_0 = 626 + A_0 - 7 = [627, 626, 624].
    //   branch 1 hidden [5, 0]: A_1 = [-2, 1], mean -1, Q_1 = 626 + A_1 + 1 = [625, 628].
    let mut net = with_i16_heads(net);
    let model = load(&net.encode().unwrap());
    assert_eq!(model.head_activations(), ActivationWidth::I16);
    let mut s = Scratch::new();
    let d = model.forward(&[1.0, -2.0, 3.0], &mut s).unwrap();
    assert_eq!(d.value(), 626);
    assert_eq!(d.q_values(0), Some(&[627, 626, 624][..]));
    assert_eq!(d.q_values(1), Some(&[625, 628][..]));
    assert_eq!(d.indices(), &[0, 1]);
    assert_eq!(model.forward_quantized_portable(&[3, -3, 7], &mut s), Ok(d));
    // A hidden value past 32767 clamps there: 33 000 + 15 = 33 015 -> 32 767;
    // V = 3 + 2 * 32 767 - 7 = 65 530.
    net.value.hidden.bias[0] = 33_000;
    let d = load(&net.encode().unwrap())
        .forward(&[1.0, -2.0, 3.0], &mut s)
        .unwrap();
    assert_eq!(d.value(), 65_530);
}

#[test]
fn input_quantization_rounds_and_clamps() {
    let model = load(&tiny().encode().unwrap());
    let mut s = Scratch::new();
    // 0.25 / 0.5 = 0.5 -> 1 (away from zero) + 1 = 2; -0.25 -> -1 + 1 = 0; 1e6 -> 127.
    let a = model.forward(&[0.25, -0.25, 1e6], &mut s).unwrap();
    let b = model.forward_quantized(&[2, 0, 127], &mut s).unwrap();
    assert_eq!(a, b);
    // -1e6 -> -128.
    let a = model.forward(&[-1e6, 0.0, 0.0], &mut s).unwrap();
    let b = model.forward_quantized(&[-128, 1, 1], &mut s).unwrap();
    assert_eq!(a, b);
    assert_eq!(
        model.forward(&[0.0, f32::NAN, 0.0], &mut s),
        Err(ForwardError::NonFiniteInput { index: 1 })
    );
    assert_eq!(
        model.forward(&[0.0, 0.0, f32::INFINITY], &mut s),
        Err(ForwardError::NonFiniteInput { index: 2 })
    );
    assert_eq!(
        model.forward(&[0.0, 0.0], &mut s),
        Err(ForwardError::InputLength {
            expected: 3,
            got: 2
        })
    );
    assert_eq!(
        model.forward_quantized(&[0; 4], &mut s),
        Err(ForwardError::InputLength {
            expected: 3,
            got: 4
        })
    );
}

#[test]
fn ties_go_to_the_lowest_index() {
    let mut net = tiny();
    // Branch 1's two rows identical: A_1 = [-2, -2], Q_1 = 26 - 2 + 2 = [26, 26].
    net.branches[1].out = layer(2, 2, &[1, 0, 1, 0], &[-9, -9], HALF, Q);
    let model = load(&net.encode().unwrap());
    let d = model
        .forward(&[1.0, -2.0, 3.0], &mut Scratch::new())
        .unwrap();
    assert_eq!(d.q_values(1), Some(&[26, 26][..]));
    assert_eq!(d.indices(), &[0, 0]);
}

#[test]
fn a_network_without_trunk_reads_the_input() {
    let mut net = tiny();
    net.shape.trunk.clear();
    net.trunk.clear();
    // Heads now read the 3 inputs directly (zero point 1 folded into their biases).
    net.value.hidden = layer(2, 3, &[1, 0, 1, 0, 1, 0], &[0, 0], ONE, RELU);
    net.branches = vec![Head {
        hidden: layer(2, 3, &[1, 1, 1, 0, 0, 1], &[0, 0], ONE, RELU),
        out: layer(3, 2, &[1, 0, 0, 1, 1, 1], &[0, 0, 0], ONE, Q),
    }];
    net.shape.sub_actions = vec![3];
    let model = load(&net.encode().unwrap());
    // x - z = [2, -4, 6]: value hidden [8, -4 -> 0]; V = 2 * 8 - 0 + 3 = 19.
    // Branch hidden [4, 6]; A = [4, 6, 10]; mean 20/3 -> 7; Q = 19 + A - 7 = [16, 18, 22].
    let d = model
        .forward(&[1.0, -2.0, 3.0], &mut Scratch::new())
        .unwrap();
    assert_eq!(d.value(), 19);
    assert_eq!(d.q_values(0), Some(&[16, 18, 22][..]));
    assert_eq!(d.indices(), &[2]);
}
