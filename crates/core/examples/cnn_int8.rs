//! One int8 CNN forward pass at paper size in a loop, for profiling:
//! `cargo run --release --example cnn_int8 -- [amx|vnni] [seconds]`.
use nlwfs_core::cnn::{
    random_int8_test_input, random_model_bytes_calibrated, CnnInt8Forward, CnnMode, CnnModel,
    FcWeights, Int8Options, Tier,
};
use std::time::Instant;

fn main() {
    eprintln!("nlwfs-core {}", nlwfs_core::cpu::summary());
    let args: Vec<String> = std::env::args().collect();
    let isa = match args.get(1).map(String::as_str) {
        Some("vnni") => Tier::Avx512Vnni,
        _ => Tier::Amx,
    };
    let secs: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(3.0);
    let (n, m) = (64, 848);
    let bytes = random_model_bytes_calibrated(n, m, 1, CnnMode::Cnn, "bench", 4).expect("model");
    let model = CnnModel::from_bytes(&bytes, "bench", None).expect("model");
    let opts = Int8Options {
        fc: FcWeights::Single,
        ..Int8Options::default()
    };
    let mut f = CnnInt8Forward::with_options(&model, isa, opts).expect("int8");
    let x = random_int8_test_input(n, 7);
    let mut out = vec![0f32; m];
    let mut t = Vec::new();
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < secs {
        let t0 = Instant::now();
        f.forward(&x, &mut out).expect("forward");
        t.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    t.sort_by(|a, b| a.total_cmp(b));
    println!("{isa:?}: {} calls, p50 {:.1} us", t.len(), t[t.len() / 2]);
}
