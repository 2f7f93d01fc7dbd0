//! The gemm convolutions equal candle's built-in ops, forward and backward, and their
//! gradients agree with central finite differences; the fused element-wise ops (SiLU, tanh,
//! sigmoid, the GRU cell) equal their compositions from candle's ops.

use candle_core::{Device, Tensor, Var};
use dynadreamer_core::kernels::conv;
use dynadreamer_core::kernels::linear::linear;

fn rel_diff(a: &Tensor, b: &Tensor) -> f32 {
    let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap();
    let scale = b.abs().unwrap().max_all().unwrap();
    diff.to_scalar::<f32>().unwrap() / scale.to_scalar::<f32>().unwrap().max(1e-6)
}

fn random(shape: &[usize], seed: u64) -> Tensor {
    // A deterministic pseudo-random fill keeps failures reproducible.
    let n: usize = shape.iter().product();
    let mut state = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let values: Vec<f32> = (0..n)
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
}

struct Case {
    input: [usize; 4],
    outputs: usize,
    kernel: usize,
    stride: usize,
    pad: usize,
}

const CASES: [Case; 4] = [
    // The tokenizer's layers: kernel 4, stride 2, padding 1.
    Case {
        input: [3, 3, 16, 16],
        outputs: 8,
        kernel: 4,
        stride: 2,
        pad: 1,
    },
    Case {
        input: [2, 8, 8, 8],
        outputs: 16,
        kernel: 4,
        stride: 2,
        pad: 1,
    },
    // Odd sizes, stride 1 and 3, no padding, rectangular images.
    Case {
        input: [2, 5, 9, 7],
        outputs: 4,
        kernel: 3,
        stride: 1,
        pad: 1,
    },
    Case {
        input: [1, 2, 12, 9],
        outputs: 3,
        kernel: 3,
        stride: 3,
        pad: 0,
    },
];

/// Gradients of Σ (y ⊙ r) for a fixed random r, from the gemm op and from candle's op.
fn grads(
    f: impl Fn(&Tensor, &Tensor, &Tensor) -> Tensor,
    x: &Var,
    w: &Var,
    b: &Var,
    seed: u64,
) -> (Tensor, [Tensor; 3]) {
    let y = f(x.as_tensor(), w.as_tensor(), b.as_tensor());
    let r = random(y.dims(), seed);
    let loss = (&y * &r).unwrap().sum_all().unwrap();
    let g = loss.backward().unwrap();
    let get = |v: &Var| g.get(v.as_tensor()).unwrap().clone();
    (y, [get(x), get(w), get(b)])
}

fn candle_conv(x: &Tensor, w: &Tensor, b: &Tensor, c: &Case) -> Tensor {
    let o = b.dim(0).unwrap();
    x.conv2d(w, c.pad, c.stride, 1, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, o, 1, 1)).unwrap())
        .unwrap()
}

fn candle_transpose(x: &Tensor, w: &Tensor, b: &Tensor, c: &Case) -> Tensor {
    let o = b.dim(0).unwrap();
    x.conv_transpose2d(w, c.pad, 0, c.stride, 1)
        .unwrap()
        .broadcast_add(&b.reshape((1, o, 1, 1)).unwrap())
        .unwrap()
}

/// Same shape, forward within 1e-5 and every gradient within 1e-4 (relative to the largest).
fn assert_same(
    what: &str,
    (y, g): (&Tensor, &[Tensor; 3]),
    (y_ref, g_ref): (&Tensor, &[Tensor; 3]),
) {
    assert_eq!(y.dims(), y_ref.dims(), "{what}");
    assert!(
        rel_diff(y, y_ref) < 1e-5,
        "{what}: forward {}",
        rel_diff(y, y_ref)
    );
    for (name, (a, r)) in ["input", "weight", "bias"].iter().zip(g.iter().zip(g_ref)) {
        assert!(
            rel_diff(a, r) < 1e-4,
            "{what}: {name} gradient {}",
            rel_diff(a, r)
        );
    }
}

#[test]
fn conv2d_matches_candle_forward_and_backward() {
    for (i, c) in CASES.iter().enumerate() {
        let seed = 10 * i as u64;
        let x = Var::from_tensor(&random(&c.input, seed)).unwrap();
        let w = Var::from_tensor(&random(
            &[c.outputs, c.input[1], c.kernel, c.kernel],
            seed + 1,
        ))
        .unwrap();
        let b = Var::from_tensor(&random(&[c.outputs], seed + 2)).unwrap();
        let (y, g) = grads(
            |x, w, b| conv::conv2d(x, w, b, c.stride, c.pad).unwrap(),
            &x,
            &w,
            &b,
            seed + 3,
        );
        let (y_ref, g_ref) = grads(|x, w, b| candle_conv(x, w, b, c), &x, &w, &b, seed + 3);
        assert_same(&format!("case {i}"), (&y, &g), (&y_ref, &g_ref));
    }
}

#[test]
fn conv_transpose2d_matches_candle_forward_and_backward() {
    for (i, c) in CASES.iter().enumerate() {
        let seed = 100 + 10 * i as u64;
        // The transposed op reads the conv's output side: its input has `outputs` channels.
        let [n, _, h, w_] = c.input;
        let small = [
            n,
            c.outputs,
            (h + 2 * c.pad - c.kernel) / c.stride + 1,
            (w_ + 2 * c.pad - c.kernel) / c.stride + 1,
        ];
        let x = Var::from_tensor(&random(&small, seed)).unwrap();
        let w = Var::from_tensor(&random(
            &[c.outputs, c.input[1], c.kernel, c.kernel],
            seed + 1,
        ))
        .unwrap();
        let b = Var::from_tensor(&random(&[c.input[1]], seed + 2)).unwrap();
        let (y, g) = grads(
            |x, w, b| conv::conv_transpose2d(x, w, b, c.stride, c.pad).unwrap(),
            &x,
            &w,
            &b,
            seed + 3,
        );
        let (y_ref, g_ref) = grads(|x, w, b| candle_transpose(x, w, b, c), &x, &w, &b, seed + 3);
        assert_same(&format!("case {i}"), (&y, &g), (&y_ref, &g_ref));
    }
}

/// Central differences of L = Σ (y ⊙ r) at a few coordinates of input, weight and bias.
#[test]
fn gradients_agree_with_finite_differences() {
    for transposed in [false, true] {
        // conv: (3, 3, 16, 16) → (3, 8, 8, 8); transposed: (3, 8, 8, 8) → (3, 3, 16, 16); the
        // weight is (8, 3, 4, 4) for both.
        let (x_shape, b_len) = if transposed {
            ([3, 8, 8, 8], 3)
        } else {
            ([3, 3, 16, 16], 8)
        };
        let tensors = [
            random(&x_shape, 7),
            random(&[8, 3, 4, 4], 8),
            random(&[b_len], 9),
        ];
        let op = |x: &Tensor, w: &Tensor, b: &Tensor| {
            if transposed {
                conv::conv_transpose2d(x, w, b, 2, 1).unwrap()
            } else {
                conv::conv2d(x, w, b, 2, 1).unwrap()
            }
        };
        let vars = tensors.clone().map(|t| Var::from_tensor(&t).unwrap());
        let (y, g) = grads(op, &vars[0], &vars[1], &vars[2], 5);
        let r = random(y.dims(), 5);
        let loss = |args: &[Tensor]| -> f64 {
            let y = op(&args[0], &args[1], &args[2]);
            (y * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap() as f64
        };
        let eps = 1e-2f32;
        for (which, grad) in g.iter().enumerate() {
            let flat = tensors[which]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let analytic = grad.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for &index in &[0, flat.len() / 3, flat.len() - 1] {
                let eval = |delta: f32| {
                    let mut v = flat.clone();
                    v[index] += delta;
                    let mut args = tensors.clone();
                    args[which] =
                        Tensor::from_vec(v, tensors[which].shape(), &Device::Cpu).unwrap();
                    loss(&args)
                };
                let numeric = (eval(eps) - eval(-eps)) / (2.0 * eps as f64);
                let a = analytic[index] as f64;
                assert!(
                    (numeric - a).abs() <= 2e-2 * a.abs().max(1.0),
                    "transposed {transposed}, tensor {which}, index {index}: analytic {a}, numeric {numeric}"
                );
            }
        }
    }
}

#[test]
fn constant_input_gets_no_gradient_and_bad_shapes_are_errors() {
    let x = random(&[2, 3, 8, 8], 1);
    let w = Var::from_tensor(&random(&[4, 3, 4, 4], 2)).unwrap();
    let b = Var::from_tensor(&random(&[4], 3)).unwrap();
    let y = conv::conv2d(&x, w.as_tensor(), b.as_tensor(), 2, 1).unwrap();
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(&x).is_none());
    assert!(g.get(w.as_tensor()).is_some());
    // Bias of the wrong length, input channels that do not match, a kernel larger than the image.
    let bad_bias = random(&[5], 4);
    let err = conv::conv2d(&x, w.as_tensor(), &bad_bias, 2, 1)
        .unwrap_err()
        .to_string();
    assert!(err.contains("bias"), "{err}");
    let wrong_channels = random(&[2, 5, 8, 8], 5);
    assert!(conv::conv2d(&wrong_channels, w.as_tensor(), b.as_tensor(), 2, 1).is_err());
    let tiny = random(&[1, 3, 2, 2], 6);
    let err = conv::conv2d(&tiny, w.as_tensor(), b.as_tensor(), 2, 0)
        .unwrap_err()
        .to_string();
    assert!(err.contains("do not fit"), "{err}");
}

/// With kernel 2, stride 2 and no padding on a 7 × 7 image, the last row and column are never
/// read: their gradient is zero, and every other pixel's gradient of Σy is Σ_o w[o][c][h%2][w%2].
#[test]
fn pixels_no_window_reads_get_zero_gradient() {
    let x = Var::from_tensor(&random(&[2, 3, 7, 7], 31)).unwrap();
    let w = random(&[4, 3, 2, 2], 32);
    let b = random(&[4], 33);
    let y = conv::conv2d(x.as_tensor(), &w, &b, 2, 0).unwrap();
    assert_eq!(y.dims(), [2, 4, 3, 3]);
    let reference = candle_conv(
        x.as_tensor(),
        &w,
        &b,
        &Case {
            input: [2, 3, 7, 7],
            outputs: 4,
            kernel: 2,
            stride: 2,
            pad: 0,
        },
    );
    assert!(rel_diff(&y, &reference) < 1e-5);
    let g = y.sum_all().unwrap().backward().unwrap();
    let dx: Vec<f32> = g
        .get(x.as_tensor())
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let w: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
    for n in 0..2 {
        for c in 0..3 {
            for h in 0..7 {
                for col in 0..7 {
                    let expected = if h == 6 || col == 6 {
                        0.0
                    } else {
                        (0..4)
                            .map(|o| w[((o * 3 + c) * 2 + h % 2) * 2 + col % 2])
                            .sum::<f32>()
                    };
                    let got = dx[((n * 3 + c) * 7 + h) * 7 + col];
                    assert!(
                        (got - expected).abs() < 1e-5,
                        "pixel {n} {c} {h} {col}: {got} vs {expected}"
                    );
                }
            }
        }
    }
}

#[test]
fn linear_matches_candle_forward_and_backward() {
    for (rows, inputs, outputs) in [(5, 7, 3), (64, 96, 40), (1, 1, 1)] {
        let x = Var::from_tensor(&random(&[rows, inputs], 41)).unwrap();
        let w = Var::from_tensor(&random(&[outputs, inputs], 42)).unwrap();
        let b = Var::from_tensor(&random(&[outputs], 43)).unwrap();
        let candle = |x: &Tensor, w: &Tensor, b: &Tensor| {
            x.matmul(&w.t().unwrap()).unwrap().broadcast_add(b).unwrap()
        };
        let (y, g) = grads(|x, w, b| linear(x, w, b).unwrap(), &x, &w, &b, 44);
        let (y_ref, g_ref) = grads(candle, &x, &w, &b, 44);
        let what = format!("{rows}×{inputs}→{outputs}");
        assert_same(&what, (&y, &g), (&y_ref, &g_ref));
    }
    let x = random(&[2, 3], 1);
    assert!(linear(&x, &random(&[4, 5], 2), &random(&[4], 3)).is_err());
}

/// The fused Adam takes the same steps as candle_nn's AdamW with weight decay off.
#[test]
fn fused_adam_matches_candle_adamw() {
    use candle_nn::Optimizer;
    use dynadreamer_core::optim::Adam;
    let start = random(&[300], 51);
    let (a, b) = (
        Var::from_tensor(&start).unwrap(),
        Var::from_tensor(&start).unwrap(),
    );
    let mut fused = Adam::new([a.clone()], 1e-2).unwrap();
    let mut reference = candle_nn::AdamW::new(
        vec![b.clone()],
        candle_nn::ParamsAdamW {
            lr: 1e-2,
            weight_decay: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let target = random(&[300], 52);
    for step in 0..20 {
        let loss = |v: &Var| {
            (v.as_tensor() - &target)
                .unwrap()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
        };
        fused.backward_step(&loss(&a)).unwrap();
        reference.backward_step(&loss(&b)).unwrap();
        let d = rel_diff(a.as_tensor(), b.as_tensor());
        assert!(d < 1e-5, "step {step}: relative difference {d}");
    }
    assert_eq!(fused.state().step, 20);
    // Moments that do not fit the parameters are refused.
    let mut wrong = fused.state().clone();
    wrong.first[0].pop();
    assert!(fused.load_state(wrong).is_err());
}

/// `edges`, then 4000 pseudo-random values in ±`scale`, as a variable; and a random cotangent.
fn activation_inputs(edges: &[f32], scale: f64, seed: u64) -> (Var, Tensor) {
    let spread = (random(&[4000], seed) * scale).unwrap();
    let x = Tensor::cat(&[Tensor::new(edges, &Device::Cpu).unwrap(), spread], 0).unwrap();
    let r = random(x.dims(), seed + 1);
    (Var::from_tensor(&x).unwrap(), r)
}

/// y = f(x) and ∂Σ(y ⊙ r)/∂x.
fn value_and_grad(f: &dyn Fn(&Tensor) -> Tensor, x: &Var, r: &Tensor) -> (Tensor, Tensor) {
    let y = f(x.as_tensor());
    let g = (&y * r).unwrap().sum_all().unwrap().backward().unwrap();
    (y, g.get(x.as_tensor()).unwrap().clone())
}

/// Element by element within 1e-6 of each value (absolute below 1e-30, where values underflow).
fn assert_close_each(name: &str, a: &Tensor, b: &Tensor) {
    let (a, b) = (a.to_vec1::<f32>().unwrap(), b.to_vec1::<f32>().unwrap());
    for (i, (a, b)) in a.iter().zip(&b).enumerate() {
        assert!(
            (a - b).abs() <= 1e-6 * b.abs() + 1e-30,
            "{name} at element {i}: {a} against {b}"
        );
    }
}

/// The fused SiLU (its own op, and inside a conv over a product cut into several tiles)
/// equals candle's `silu`, forward and backward, out to the inputs where e^−x saturates.
#[test]
fn fused_silu_matches_candle_silu() {
    let edges = [
        -200.0, -100.0, -88.0, -87.0, -30.0, -5.0, -1e-3, 0.0, 1e-3, 0.7, 5.0, 30.0, 88.0, 100.0,
    ];
    let (x, r) = activation_inputs(&edges, 12.0, 61);
    let run = |f: &dyn Fn(&Tensor) -> Tensor| value_and_grad(f, &x, &r);
    let (y, g) = run(&|x| dynadreamer_core::nn::silu(x).unwrap());
    let (y_ref, g_ref) = run(&|x| x.silu().unwrap());
    assert_close_each("silu", &y, &y_ref);
    // SiLU' crosses zero near x = −1.28, where both sides cancel: compare to the largest.
    assert!(
        rel_diff(&g, &g_ref) < 1e-6,
        "silu gradient {}",
        rel_diff(&g, &g_ref)
    );

    let c = Case {
        input: [4, 16, 32, 32],
        outputs: 32,
        kernel: 4,
        stride: 2,
        pad: 1,
    };
    // A transposed conv of the same weight shape maps 32 channels at 16² back to 16 at 32².
    for transposed in [false, true] {
        let (input, outputs) = if transposed {
            ([4, 32, 16, 16], 16)
        } else {
            (c.input, c.outputs)
        };
        let x = Var::from_tensor(&random(&input, 63)).unwrap();
        let w = Var::from_tensor(&(random(&[32, 16, 4, 4], 64) * 0.3).unwrap()).unwrap();
        let b = Var::from_tensor(&random(&[outputs], 65)).unwrap();
        let fused = |x: &Tensor, w: &Tensor, b: &Tensor| {
            let post = conv::Post::Silu;
            if transposed {
                conv::conv_transpose2d_post(x, w, b, 2, 1, post).unwrap()
            } else {
                conv::conv2d_post(x, w, b, 2, 1, post).unwrap()
            }
        };
        let reference = |x: &Tensor, w: &Tensor, b: &Tensor| {
            let y = if transposed {
                candle_transpose(x, w, b, &c)
            } else {
                candle_conv(x, w, b, &c)
            };
            y.silu().unwrap()
        };
        let (y, g) = grads(fused, &x, &w, &b, 66);
        let (y_ref, g_ref) = grads(reference, &x, &w, &b, 66);
        let what = if transposed {
            "conv_transpose2d + SiLU"
        } else {
            "conv2d + SiLU"
        };
        assert_same(what, (&y, &g), (&y_ref, &g_ref));
    }
}

/// The fused tanh and sigmoid equal candle's `tanh` and the exact 1/(1 + e^−x), forward
/// (element by element) and backward (tanh against candle's gradient, sigmoid against
/// σ(1 − σ), which the composed reference cannot give where e^−x overflows), across the switch
/// of tanh's two branches at |x| = 1/4.
#[test]
fn fused_tanh_and_sigmoid_match_candle() {
    let edges = [
        -100.0, -20.0, -3.0, -0.2500001, -0.25, -0.2499999, -1e-3, -1e-7, 0.0, 1e-7, 1e-3,
        0.2499999, 0.25, 0.2500001, 0.6, 3.0, 9.0, 20.0, 100.0,
    ];
    let (x, r) = activation_inputs(&edges, 6.0, 71);
    let run = |f: &dyn Fn(&Tensor) -> Tensor| value_and_grad(f, &x, &r);
    let (y, g) = run(&|x| dynadreamer_core::nn::tanh(x).unwrap());
    let (y_ref, g_ref) = run(&|x| x.tanh().unwrap());
    assert_close_each("tanh", &y, &y_ref);
    assert!(
        rel_diff(&g, &g_ref) < 1e-6,
        "tanh gradient {}",
        rel_diff(&g, &g_ref)
    );

    let (y, g) = run(&|x| dynadreamer_core::nn::sigmoid(x).unwrap());
    let y_ref = (x.neg().unwrap().exp().unwrap() + 1.0)
        .unwrap()
        .recip()
        .unwrap();
    assert_close_each("sigmoid", &y, &y_ref);
    let g_ref = (&r * (&y_ref * (1.0 - &y_ref).unwrap()).unwrap()).unwrap();
    assert!(
        rel_diff(&g, &g_ref) < 1e-6,
        "sigmoid gradient {}",
        rel_diff(&g, &g_ref)
    );
}

/// The fused GRU cell equals its composition from candle's ops, forward and in the gradients
/// of all three inputs, with gate pre-activations out to ±12.
#[test]
fn fused_gru_cell_matches_its_composition() {
    let (batch, hidden) = (5, 7);
    let var = |shape: &[usize], seed, scale: f64| {
        Var::from_tensor(&(random(shape, seed) * scale).unwrap()).unwrap()
    };
    let xi = var(&[batch, 3 * hidden], 81, 6.0);
    let hh = var(&[batch, 3 * hidden], 82, 6.0);
    let h = var(&[batch, hidden], 83, 1.0);
    let composed = |xi: &Tensor, hh: &Tensor, h: &Tensor| {
        let gate = |t: &Tensor, k: usize| t.narrow(1, k * hidden, hidden).unwrap();
        let sigmoid = |t: Tensor| {
            (t.neg().unwrap().exp().unwrap() + 1.0)
                .unwrap()
                .recip()
                .unwrap()
        };
        let r = sigmoid((gate(xi, 0) + gate(hh, 0)).unwrap());
        let z = sigmoid((gate(xi, 1) + gate(hh, 1)).unwrap());
        let n = (gate(xi, 2) + (&r * gate(hh, 2)).unwrap())
            .unwrap()
            .tanh()
            .unwrap();
        (((1.0 - &z).unwrap() * &n).unwrap() + (&z * h).unwrap()).unwrap()
    };
    let (y, g) = grads(
        |a, b, c| dynadreamer_core::nn::gru_cell(a, b, c).unwrap(),
        &xi,
        &hh,
        &h,
        84,
    );
    let (y_ref, g_ref) = grads(composed, &xi, &hh, &h, 84);
    assert!(
        rel_diff(&y, &y_ref) < 1e-6,
        "forward {}",
        rel_diff(&y, &y_ref)
    );
    for (name, (a, r)) in ["xi", "hh", "h"].iter().zip(g.iter().zip(&g_ref)) {
        assert!(rel_diff(a, r) < 1e-5, "{name} gradient {}", rel_diff(a, r));
    }
    // Shapes that do not fit are an error, not a wrong answer.
    let short = random(&[batch, 2 * hidden], 85);
    assert!(dynadreamer_core::nn::gru_cell(&short, hh.as_tensor(), h.as_tensor()).is_err());
}
