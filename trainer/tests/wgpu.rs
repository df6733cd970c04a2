//! The wgpu backend (Vulkan) against the flex CPU backend: the same network, seed and data,
//! trained the same steps on each, must end at the same parameters and losses, and the trained
//! network must predict the same controls on held-out states.
//!
//! Built only with `--features wgpu`; it needs a Vulkan driver. CI has no GPU and runs it on
//! Mesa's software Vulkan, lavapipe (`.ci/run` installs Debian's `mesa-vulkan-drivers`):
//! `cargo test -p trainer --features wgpu --test wgpu`.

use burn::tensor::Device;
use trainer::backend::Backend;
use trainer::metrics::mse;
use trainer::mlp::{Activation, Mlp, MlpSpec, NetworkShape};
use trainer::preprocessing::Pairs;
use trainer::training::Stepper;

/// Adam steps per network: enough for the two paths' rounding to compound.
const STEPS: usize = 60;
const LEARNING_RATE: f64 = 3e-3;
const BATCH_ROWS: usize = 256;
/// The quadcopter's network: 5 states in, 2 controls out.
const INPUTS: usize = 5;
const OUTPUTS: usize = 2;
const SHAPE: NetworkShape = NetworkShape {
    inputs: INPUTS,
    outputs: OUTPUTS,
};
/// Largest difference of any parameter (parameters are O(0.1–1)) after [`STEPS`] steps, or of
/// any predicted control. Measured on lavapipe (Mesa 22.3, Debian 12): parameters within
/// 5.4e-7 (ReLU) and 8.9e-8 (softplus), predictions within 2.7e-7 and 6.7e-7, from f32
/// kernels that sum in different orders.
const PARAMETER_TOLERANCE: f32 = 2e-5;
/// Relative difference of a minibatch or held-out loss (measured on the held-out states:
/// 6.6e-7 ReLU, 6.9e-8 softplus).
const LOSS_TOLERANCE: f64 = 2e-5;

/// Row-major states spread over ±1.5 and smooth targets inside tanh's range.
fn synthetic(rows: usize, phase: f32) -> (Vec<f32>, Vec<f32>) {
    let inputs: Vec<f32> = (0..rows * INPUTS)
        .map(|i| ((i as f32 + phase) * 0.731).sin() * 1.5)
        .collect();
    let targets = (0..rows)
        .flat_map(|r| {
            let x = &inputs[r * INPUTS..(r + 1) * INPUTS];
            [
                (0.6 * x[0] - 0.3 * x[1] * x[2]).tanh() * 0.8,
                (0.4 * x[3] + 0.2 * x[4].powi(2) - 0.1).tanh() * 0.8,
            ]
        })
        .collect();
    (inputs, targets)
}

fn parameters(model: &Mlp) -> Vec<f32> {
    model
        .layers()
        .iter()
        .flat_map(|l| l.weight.iter().chain(&l.bias).copied().collect::<Vec<_>>())
        .collect()
}

fn relative(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(f64::MIN_POSITIVE)
}

#[test]
fn wgpu_trains_and_predicts_as_flex_does() {
    let gpu = Backend::Wgpu
        .device()
        .unwrap_or_else(|e| panic!("the wgpu test needs a Vulkan driver: {e}"));
    let flex = Device::flex();
    let rows = 2048;
    let (inputs, targets) = synthetic(rows, 0.0);
    let order: Vec<u32> = (0..rows as u32).collect();
    let train = Pairs::scaled(&inputs, &targets, SHAPE, &order);
    let held_out_rows = 1000;
    let (held_inputs, held_targets) = synthetic(held_out_rows, 0.5);
    let held_order: Vec<u32> = (0..held_out_rows as u32).collect();
    let held_out = Pairs::scaled(&held_inputs, &held_targets, SHAPE, &held_order);

    for activation in [Activation::Relu, Activation::Softplus] {
        let spec = MlpSpec {
            units: 32,
            layers: 3,
            activation,
        };
        let initial = Mlp::init(&spec, SHAPE, 7, &flex).unwrap();
        let on_gpu = Mlp::from_layers(initial.layers(), activation, &gpu).unwrap();
        let mut cpu = Stepper::new(&initial, 1e-7, &flex).unwrap();
        let mut wgpu = Stepper::new(&on_gpu, 1e-7, &gpu).unwrap();

        let (mut first, mut last) = (0.0, 0.0);
        for step in 0..STEPS {
            let start = (step * BATCH_ROWS) % (rows - BATCH_ROWS);
            let batch = &order[start..start + BATCH_ROWS];
            let a = f64::from(cpu.step(&train, batch, LEARNING_RATE));
            let b = f64::from(wgpu.step(&train, batch, LEARNING_RATE));
            assert!(
                relative(b, a) <= LOSS_TOLERANCE,
                "{activation} step {step}: wgpu loss {b} against flex {a}"
            );
            if step == 0 {
                first = a;
            }
            last = a;
        }
        assert!(
            last < 0.5 * first,
            "{activation}: {STEPS} steps must train (loss {first} -> {last})"
        );

        let (ours, theirs) = (cpu.snapshot().unwrap(), wgpu.snapshot().unwrap());
        let parameter_gap = parameters(&ours)
            .iter()
            .zip(parameters(&theirs))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            parameter_gap <= PARAMETER_TOLERANCE,
            "{activation}: parameters differ by up to {parameter_gap:e} after {STEPS} steps"
        );

        // Evaluated on held-out states: the loss, and each predicted control.
        let (flex_loss, wgpu_loss) = (mse(&ours, &held_out), mse(&theirs, &held_out));
        assert!(
            relative(wgpu_loss, flex_loss) <= LOSS_TOLERANCE,
            "{activation}: held-out loss {wgpu_loss} on wgpu against {flex_loss} on flex"
        );
        let (p, q) = (ours.predict(&held_inputs), theirs.predict(&held_inputs));
        assert_eq!(q.len(), held_out_rows * OUTPUTS);
        let prediction_gap = p
            .iter()
            .zip(&q)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            prediction_gap <= PARAMETER_TOLERANCE,
            "{activation}: predictions differ by up to {prediction_gap:e}"
        );
        eprintln!(
            "{activation}: loss {first:.4e} -> {last:.4e}; parameters within {parameter_gap:.2e}, \
             predictions within {prediction_gap:.2e}; held-out loss {flex_loss:.6e} (flex), \
             {wgpu_loss:.6e} (wgpu), relative gap {:.2e}",
            relative(wgpu_loss, flex_loss)
        );
    }
}
