//! Mixed precision: autocast scopes with a chosen dtype (through
//! `csrc/amp_shim.cpp`, since tch only toggles CUDA autocast and cannot pick
//! the dtype) and the fp16 loss scaler.
//!
//! - `bf16`: autocast on the run's device, CPU or CUDA; bf16 has fp32's
//!   exponent range, so no loss scaling.
//! - `fp16`: autocast on CUDA (libtorch has no fp16 autocast on CPU, so a
//!   CPU run computes in fp32) with dynamic loss scaling as PyTorch's
//!   `GradScaler`: the loss is multiplied by the scale before backward, the
//!   gradients divided by it before clipping; a step whose gradients hold an
//!   inf or NaN is skipped and the scale halved; after `growth_interval`
//!   good steps in a row the scale doubles.

use tch::{Device, Kind, Tensor};

use crate::config::Precision;

extern "C" {
    fn egossl_autocast_enter(device: i32, dtype: i32) -> i32;
    fn egossl_autocast_exit(device: i32, previous: i32);
}

impl Precision {
    /// Whether autocast changes anything on `device`.
    pub fn autocasts_on(self, device: Device) -> bool {
        match self {
            Self::Fp32 => false,
            Self::Fp16 => device.is_cuda(),
            Self::Bf16 => true,
        }
    }

    /// Whether the loss is scaled (fp16 where it autocasts).
    pub fn scales_loss_on(self, device: Device) -> bool {
        self == Self::Fp16 && device.is_cuda()
    }
}

/// Whether this CPU multiplies bf16 in hardware (AVX-512 BF16 or AMX), so
/// that bf16 autocast is faster than fp32 rather than emulated (Linux's
/// /proc/cpuinfo flags; false where they cannot be read).
pub fn cpu_has_native_bf16() -> bool {
    crate::util::cpu_has_flag("avx512_bf16") || crate::util::cpu_has_flag("amx_bf16")
}

/// Runs `f` under autocast to `precision` on `device` (no-op when it would not cast).
pub fn autocast<T>(precision: Precision, device: Device, f: impl FnOnce() -> T) -> T {
    if !precision.autocasts_on(device) {
        return f();
    }
    let device_code = if device.is_cuda() { 1 } else { 0 };
    let dtype = if precision == Precision::Bf16 { 1 } else { 0 };
    struct Exit(i32, i32);
    impl Drop for Exit {
        fn drop(&mut self) {
            // SAFETY: restores the state `egossl_autocast_enter` returned, on the same thread.
            unsafe { egossl_autocast_exit(self.0, self.1) }
        }
    }
    // SAFETY: plain calls into libtorch's thread-local autocast state.
    let _exit = Exit(device_code, unsafe { egossl_autocast_enter(device_code, dtype) });
    f()
}

/// Dynamic loss scaling for fp16 (PyTorch `GradScaler` defaults).
#[derive(Clone, Debug, PartialEq)]
pub struct LossScaler {
    pub scale: f64,
    /// Good steps since the scale last changed.
    pub good_steps: u64,
    pub growth_interval: u64,
}

impl Default for LossScaler {
    fn default() -> Self {
        Self { scale: 65536.0, good_steps: 0, growth_interval: 2000 }
    }
}

impl LossScaler {
    /// Divides the gradients by the scale; true when all are finite (the step
    /// may go ahead). One device-to-host read per step, not one per tensor.
    pub fn unscale(&self, grads: &[Tensor]) -> bool {
        tch::no_grad(|| {
            let finite: Vec<Tensor> = grads
                .iter()
                .filter(|g| g.defined())
                .map(|g| {
                    let _ = g.shallow_clone().g_div_scalar_(self.scale);
                    g.isfinite().all()
                })
                .collect();
            finite.is_empty() || Tensor::stack(&finite, 0).all().int64_value(&[]) == 1
        })
    }

    /// After a step: halve on overflow (and restart counting), double after `growth_interval` good steps.
    pub fn update(&mut self, finite: bool) {
        if !finite {
            self.scale *= 0.5;
            self.good_steps = 0;
            return;
        }
        self.good_steps += 1;
        if self.good_steps >= self.growth_interval {
            self.scale *= 2.0;
            self.good_steps = 0;
        }
    }

}

/// The loss scaler's state in a checkpoint: [scale, good steps].
const AMP_SCALER: &str = "amp_loss_scaler";

impl super::Stateful for LossScaler {
    fn state(&self) -> Vec<(String, Tensor)> {
        vec![(AMP_SCALER.to_owned(), Tensor::from_slice(&[self.scale, self.good_steps as f64]).to_kind(Kind::Double))]
    }

    /// A checkpoint from an fp32 run has no scaler state: the scaler starts fresh.
    fn load_state(&mut self, state: &std::collections::BTreeMap<String, Tensor>) -> anyhow::Result<()> {
        let v = state.get(AMP_SCALER).map(|t| Vec::<f64>::try_from(t.to_kind(Kind::Double))).transpose()?.unwrap_or_default();
        if let [scale, good] = v[..] {
            self.scale = scale;
            self.good_steps = good as u64;
        }
        Ok(())
    }
}
