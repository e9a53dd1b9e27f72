//! CRF-RNN layer speed through burn (forward, and forward + backward on the autodiff device), 23 classes, T = 5.
//! Run: `cargo bench -p matfusion-segment --bench crf_rnn` (prints `key: value` lines).

use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use matfusion_segment::{CrfRnn, CrfRnnConfig};

fn noise(seed: u64, n: usize) -> Vec<f32> {
    matfusion_crf::testing::uniform_f32(seed, n)
}

fn main() {
    let classes = 23;
    println!("threads: {}", rayon::current_num_threads());
    for (h, w) in [(224usize, 224usize), (500, 500)] {
        let config = CrfRnnConfig::default();
        let logits: Vec<f32> = noise(1, classes * h * w).iter().map(|v| 4.0 * v - 2.0).collect();
        let image: Vec<f32> = noise(2, 3 * h * w).iter().map(|v| (v * 8.0).floor() * 32.0).collect();
        let plain = Device::flex();
        let layer = CrfRnn::new(classes, config.clone(), &plain);
        let start = Instant::now();
        let q = layer
            .forward(
                Tensor::from_data(TensorData::new(logits.clone(), [1, classes, h, w]), &plain),
                Tensor::from_data(TensorData::new(image.clone(), [1, 3, h, w]), &plain),
            )
            .expect("shapes fit");
        let _ = q.into_data();
        println!("{h}x{w}_forward_ms: {:.1}", start.elapsed().as_secs_f64() * 1000.0);
        let device = Device::flex().autodiff();
        let layer = CrfRnn::new(classes, config, &device);
        let start = Instant::now();
        let x = Tensor::from_data(TensorData::new(logits, [1, classes, h, w]), &device).require_grad();
        let q = layer
            .forward(x.clone(), Tensor::from_data(TensorData::new(image, [1, 3, h, w]), &device))
            .expect("shapes fit");
        let forward = start.elapsed();
        let grads = q.sum().backward();
        let _ = x.grad(&grads).expect("logits gradient").into_data();
        let total = start.elapsed();
        println!("{h}x{w}_autodiff_forward_ms: {:.1}", forward.as_secs_f64() * 1000.0);
        println!("{h}x{w}_backward_ms: {:.1}", (total - forward).as_secs_f64() * 1000.0);
        println!("{h}x{w}_forward_backward_ms: {:.1}", total.as_secs_f64() * 1000.0);
    }
}
