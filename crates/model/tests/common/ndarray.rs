//! The ndarray CPU device for the model's tests and benchmarks, in one place. Burn 0.22
//! deprecates its ndarray backend in favour of flex; our users name it, so it stays built and
//! tested, and this is where the deprecation is acknowledged (the trainer's binaries have
//! `trainer::ndarray_device`).

use burn::tensor::Device;

/// `Device::ndarray()`, without the deprecation warning at every call.
pub fn ndarray_device() -> Device {
    #[allow(deprecated)]
    Device::ndarray()
}
