//! Proves the libtorch set-up: tch links the torch wheel's libtorch, runs a tensor
//! computation and autograd on the CPU, and the binary loads without LD_LIBRARY_PATH
//! tricks (the rpath from build.rs).

use policy::device::DeviceChoice;
use tch::{Device, Kind, Tensor};

#[test]
fn matmul_and_gradient_on_cpu() {
    let a = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).reshape([2, 2]);
    let b = Tensor::from_slice(&[5.0f32, 6.0, 7.0, 8.0]).reshape([2, 2]);
    let c = a.matmul(&b);
    let got: Vec<f32> = c.flatten(0, -1).try_into().unwrap();
    assert_eq!(got, vec![19.0, 22.0, 43.0, 50.0]);

    // d/dx sum(x^2) = 2x
    let x = Tensor::from_slice(&[1.5f64, -2.0, 0.25]).set_requires_grad(true);
    let y = (&x * &x).sum(Kind::Double);
    y.backward();
    let g: Vec<f64> = x.grad().try_into().unwrap();
    assert_eq!(g, vec![3.0, -4.0, 0.5]);
}

#[test]
fn cpu_is_always_available_and_cuda_errors_clearly_when_absent() {
    assert_eq!(DeviceChoice::Cpu.resolve().unwrap(), Device::Cpu);
    let n = tch::Cuda::device_count();
    let err = DeviceChoice::Cuda(n as usize).resolve().unwrap_err();
    assert!(err.contains("GPU"), "{err}");
}
