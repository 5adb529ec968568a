//! libtorch calls tch does not bind, through `csrc/kernels_shim.cpp`: the
//! fused AdamW step, `_foreach_` arithmetic for the EMA teacher and for
//! clipping (on a GPU each replaces a loop of small kernels per parameter
//! tensor by a few launches; on a CPU, one parallel loop over all tensors),
//! the channels-last layout convolutions run fastest in, and a per-thread
//! count of host reads for tests.

use std::os::raw::{c_char, c_int};

use anyhow::{bail, Result};
use tch::Tensor;

type Raw = *const torch_sys::C_tensor;

extern "C" {
    fn egossl_fused_adamw(params: *const Raw, grads: *const Raw, exp_avgs: *const Raw, exp_avg_sqs: *const Raw, steps: *const Raw, n: c_int, lr: f64, beta1: f64, beta2: f64, weight_decay: f64, eps: f64, err: *mut c_char, err_len: usize) -> c_int;
    fn egossl_foreach_ema(targets: *const Raw, sources: *const Raw, n: c_int, momentum: f64, err: *mut c_char, err_len: usize) -> c_int;
    fn egossl_foreach_norms(tensors: *const Raw, n: c_int, err: *mut c_char, err_len: usize) -> *mut torch_sys::C_tensor;
    fn egossl_foreach_scale(tensors: *const Raw, n: c_int, factors: Raw, err: *mut c_char, err_len: usize) -> c_int;
    fn egossl_channels_last(t: Raw, err: *mut c_char, err_len: usize) -> *mut torch_sys::C_tensor;
    fn egossl_host_reads_start() -> u64;
    fn egossl_host_reads_stop(handle: u64) -> i64;
}

const ERR_LEN: usize = 2048;

fn pointers(tensors: &[Tensor]) -> Vec<Raw> {
    tensors.iter().map(|t| t.as_ptr()).collect()
}

fn check(what: &str, failed: bool, err: &[u8]) -> Result<()> {
    if failed {
        let end = err.iter().position(|&b| b == 0).unwrap_or(err.len());
        bail!("{what}: {}", String::from_utf8_lossy(&err[..end]));
    }
    Ok(())
}

/// One AdamW step on every tensor of `params` in place (libtorch's
/// `_fused_adamw_`): p *= 1 - lr wd, then Adam with bias correction at each
/// tensor's step in `steps` (0-d float tensors, incremented here). All
/// slices have the same length; gradients must be defined.
#[allow(clippy::too_many_arguments)]
pub fn fused_adamw(params: &[Tensor], grads: &[Tensor], exp_avgs: &[Tensor], exp_avg_sqs: &[Tensor], steps: &[Tensor], lr: f64, betas: [f64; 2], weight_decay: f64, eps: f64) -> Result<()> {
    let n = params.len();
    assert!([grads.len(), exp_avgs.len(), exp_avg_sqs.len(), steps.len()].iter().all(|&l| l == n), "one gradient, moment pair and step per parameter");
    let (p, g, m, v, s) = (pointers(params), pointers(grads), pointers(exp_avgs), pointers(exp_avg_sqs), pointers(steps));
    let mut err = vec![0u8; ERR_LEN];
    // SAFETY: the tensors outlive the call; libtorch updates them in place.
    let rc = unsafe { egossl_fused_adamw(p.as_ptr(), g.as_ptr(), m.as_ptr(), v.as_ptr(), s.as_ptr(), n as c_int, lr, betas[0], betas[1], weight_decay, eps, err.as_mut_ptr() as *mut c_char, ERR_LEN) };
    check("fused AdamW", rc != 0, &err)
}

/// targets <- momentum targets + (1 - momentum) sources, in place, pairwise.
pub fn ema(targets: &[Tensor], sources: &[Tensor], momentum: f64) -> Result<()> {
    assert_eq!(targets.len(), sources.len(), "one source per target");
    let (t, s) = (pointers(targets), pointers(sources));
    let mut err = vec![0u8; ERR_LEN];
    // SAFETY: as above.
    let rc = unsafe { egossl_foreach_ema(t.as_ptr(), s.as_ptr(), t.len() as c_int, momentum, err.as_mut_ptr() as *mut c_char, ERR_LEN) };
    check("foreach EMA", rc != 0, &err)
}

/// The L2 norm of each tensor, as one 1-D f64 tensor on their device.
pub fn norms(tensors: &[Tensor]) -> Result<Tensor> {
    let t = pointers(tensors);
    let mut err = vec![0u8; ERR_LEN];
    // SAFETY: as above; the shim returns a new tensor that Rust then owns.
    let raw = unsafe { egossl_foreach_norms(t.as_ptr(), t.len() as c_int, err.as_mut_ptr() as *mut c_char, ERR_LEN) };
    check("foreach norms", raw.is_null(), &err)?;
    Ok(unsafe { Tensor::from_ptr(raw) })
}

/// tensors[i] *= factors[i] in place (`factors` 1-D, one entry per tensor).
pub fn scale(tensors: &[Tensor], factors: &Tensor) -> Result<()> {
    let t = pointers(tensors);
    let mut err = vec![0u8; ERR_LEN];
    // SAFETY: as above.
    let rc = unsafe { egossl_foreach_scale(t.as_ptr(), t.len() as c_int, factors.as_ptr(), err.as_mut_ptr() as *mut c_char, ERR_LEN) };
    check("foreach scale", rc != 0, &err)
}

/// `images` [B, C, H, W] stored channels-last (NHWC): the same tensor to
/// every op, but oneDNN's (CPU) and cuDNN's convolutions run faster on it,
/// and their outputs stay channels-last through the network.
pub fn channels_last(images: &Tensor) -> Result<Tensor> {
    let mut err = vec![0u8; ERR_LEN];
    // SAFETY: as above; the shim returns a new tensor that Rust then owns.
    let raw = unsafe { egossl_channels_last(images.as_ptr(), err.as_mut_ptr() as *mut c_char, ERR_LEN) };
    check("channels-last copy", raw.is_null(), &err)?;
    Ok(unsafe { Tensor::from_ptr(raw) })
}

/// Host reads of tensor values (libtorch's `_local_scalar_dense`, what
/// `item()` and tch's `double_value` run) made on this thread while `f`
/// runs, with its result. A GPU step stalls on each one. The CPU fused
/// AdamW kernel's reads of its step counters from host memory are not
/// counted (no transfer; the CUDA kernel reads them on the device).
pub fn count_host_reads<T>(f: impl FnOnce() -> T) -> (i64, T) {
    // SAFETY: registers and removes a thread-local observer in libtorch.
    let handle = unsafe { egossl_host_reads_start() };
    let out = f();
    (unsafe { egossl_host_reads_stop(handle) }, out)
}
