//! CRF-RNN layer speed through burn (forward, and forward + backward on the autodiff device), 23 classes, T = 5.
//! Run: `cargo bench -p matfusion-segment --bench crf_rnn` (prints `key: value` lines).

use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use matfusion_segment::{CrfRnn, CrfRnnConfig};

fn noise(seed: u64, n: usize) -> Vec<f32> {
    matfusion_crf::testing::uniform_f32(seed, n)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    // As the `matfusion` tool runs (see `matfusion_core::memory`).
    println!("allocator_keeps_freed_memory: {}", matfusion_core::memory::keep_freed_memory());
    let classes = 23;
    let repeats = 3;
    println!("threads: {}", rayon::current_num_threads());
    println!("repeats: {repeats} (medians)");
    for (h, w) in [(224usize, 224usize), (500, 500)] {
        let config = CrfRnnConfig::default();
        let logits: Vec<f32> = noise(1, classes * h * w).iter().map(|v| 4.0 * v - 2.0).collect();
        let image: Vec<f32> = noise(2, 3 * h * w).iter().map(|v| (v * 8.0).floor() * 32.0).collect();
        let plain = Device::flex();
        let layer = CrfRnn::new(classes, config.clone(), &plain);
        let forward: Vec<f64> = (0..repeats)
            .map(|_| {
                let start = Instant::now();
                let x = Tensor::from_data(TensorData::new(logits.clone(), [1, classes, h, w]), &plain);
                let img = Tensor::from_data(TensorData::new(image.clone(), [1, 3, h, w]), &plain);
                let _ = layer.forward(x, img).expect("shapes fit").into_data();
                start.elapsed().as_secs_f64() * 1000.0
            })
            .collect();
        println!("{h}x{w}_forward_ms: {:.1}", median(forward));
        let device = Device::flex().autodiff();
        let layer = CrfRnn::new(classes, config, &device);
        let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
        for _ in 0..repeats {
            let start = Instant::now();
            let x = Tensor::from_data(TensorData::new(logits.clone(), [1, classes, h, w]), &device).require_grad();
            let img = Tensor::from_data(TensorData::new(image.clone(), [1, 3, h, w]), &device);
            let q = layer.forward(x.clone(), img).expect("shapes fit");
            let forward = start.elapsed();
            let grads = q.sum().backward();
            let _ = x.grad(&grads).expect("logits gradient").into_data();
            fwd.push(forward.as_secs_f64() * 1000.0);
            bwd.push((start.elapsed() - forward).as_secs_f64() * 1000.0);
        }
        let (f, b) = (median(fwd), median(bwd));
        println!("{h}x{w}_autodiff_forward_ms: {f:.1}");
        println!("{h}x{w}_backward_ms: {b:.1}");
        println!("{h}x{w}_forward_backward_ms: {:.1}", f + b);
    }
}
