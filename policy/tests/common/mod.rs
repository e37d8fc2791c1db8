//! A small synthetic ACT HDF5 dataset and training options for the policy tests.
#![allow(dead_code)]

use policy::checkpoint;
use policy::config::ActConfig;
use policy::train::TrainOptions;
use schemas::preprocess::Arms;
use std::path::Path;
use tch::Device;

pub fn write_episode(path: &Path, t_len: usize, phase: f32) {
    write_episode_of(path, t_len, phase, Arms::Both)
}

/// An episode whose state and action hold `arms` (7 or 14 wide), with the `arms`
/// attribute `host build --arms` writes (none for both, as files before it).
pub fn write_episode_of(path: &Path, t_len: usize, phase: f32, arms: Arms) {
    let f = hdf5::File::create(path).unwrap();
    f.new_attr::<bool>()
        .create("sim")
        .unwrap()
        .write_scalar(&true)
        .unwrap();
    if arms != Arms::Both {
        let v: hdf5::types::VarLenUnicode = arms.as_str().parse().unwrap();
        f.new_attr::<hdf5::types::VarLenUnicode>()
            .create("arms")
            .unwrap()
            .write_scalar(&v)
            .unwrap();
    }
    let n = arms.dim();
    let row = |t: usize, k: usize| ((t as f32) * 0.1 + phase + k as f32).sin();
    let qpos: Vec<f32> = (0..t_len * n).map(|i| row(i / n, i % n)).collect();
    let action: Vec<f32> = (0..t_len * n).map(|i| row(i / n + 1, i % n)).collect();
    let force: Vec<f32> = (0..t_len * 6).map(|i| 0.1 * row(i / 6, i % 6)).collect();
    let put = |name: &str, v: &[f32], dim: usize| {
        f.new_dataset_builder()
            .with_data(&ndarray::Array2::from_shape_vec((t_len, dim), v.to_vec()).unwrap())
            .create(name)
            .unwrap();
    };
    f.create_group("observations").unwrap();
    f.create_group("observations/images").unwrap();
    put("observations/qpos", &qpos, n);
    put("observations/qvel", &vec![0.0; t_len * n], n);
    put("observations/force", &force, 6);
    put("action", &action, n);
    for (c, cam) in ["left", "right"].iter().enumerate() {
        let img = ndarray::Array4::from_shape_fn((t_len, 24, 32, 3), |(t, y, x, ch)| {
            ((t * 7 + y * 3 + x * 5 + ch * 40 + c * 11) % 256) as u8
        });
        f.new_dataset_builder()
            .with_data(&img)
            .create(format!("observations/images/{cam}").as_str())
            .unwrap();
    }
}

pub fn dataset(dir: &Path) {
    dataset_of(dir, Arms::Both)
}

pub fn dataset_of(dir: &Path, arms: Arms) {
    std::fs::create_dir_all(dir).unwrap();
    for e in 0..3 {
        write_episode_of(
            &dir.join(format!("episode_{e}.hdf5")),
            12 + e * 3,
            e as f32,
            arms,
        );
    }
}

pub fn cfg(use_force: bool) -> ActConfig {
    ActConfig {
        use_force,
        image_height: 32,
        image_width: 32,
        chunk_size: 6,
        batch_size: 2,
        hidden_dim: 32,
        dim_feedforward: 64,
        backbone_width: 8,
        ..ActConfig::tiny()
    }
}

pub fn opts(data: &Path, out: &Path, use_force: bool, steps: u64) -> TrainOptions {
    TrainOptions {
        data: data.to_owned(),
        cameras: vec!["left".into(), "right".into()],
        out: out.to_owned(),
        config: cfg(use_force),
        steps,
        seed: 42,
        device: Device::Cpu,
        eval_every: 2,
        val_batches: 1,
        resume: false,
        progress: false,
        pretrained: None,
    }
}

pub fn weights(dir: &Path) -> Vec<u8> {
    std::fs::read(dir.join(checkpoint::WEIGHTS)).unwrap()
}
