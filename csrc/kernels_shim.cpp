// libtorch calls tch does not bind: the fused AdamW step (one kernel launch
// per parameter group on CUDA, one parallel loop on CPU, instead of several
// small kernels per tensor), `_foreach_` arithmetic for the EMA teacher and
// gradient clipping, the channels-last memory layout, and a per-thread count
// of host reads (`aten::_local_scalar_dense`, what `item()` runs) for tests.
// Every call catches C++ exceptions and returns their text.

#include <ATen/ATen.h>
#include <ATen/record_function.h>

#include <cstring>
#include <vector>

namespace {

void write_error(const std::exception& e, char* err, size_t len) {
  if (err && len > 0) {
    std::strncpy(err, e.what(), len - 1);
    err[len - 1] = '\0';
  }
}

std::vector<at::Tensor> list_of(at::Tensor** tensors, int n) {
  std::vector<at::Tensor> out;
  out.reserve(n);
  for (int i = 0; i < n; ++i) out.push_back(*tensors[i]);
  return out;
}

thread_local long host_reads = 0;
// Set while the CPU fused AdamW kernel runs: it reads each tensor's step
// counter with item() from host memory, which is no device transfer (the
// CUDA kernel reads the counters on the device), so those reads are not counted.
thread_local bool in_cpu_optimizer = false;

}  // namespace

extern "C" {

// AdamW on n parameters in place: the decoupled decay p *= 1 - lr * wd,
// then Adam with bias correction at each tensor's step (incremented here).
int egossl_fused_adamw(at::Tensor** params, at::Tensor** grads, at::Tensor** exp_avgs, at::Tensor** exp_avg_sqs,
                       at::Tensor** steps, int n, double lr, double beta1, double beta2, double weight_decay, double eps,
                       char* err, size_t err_len) {
  try {
    if (n == 0) return 0;
    auto step_list = list_of(steps, n);
    at::_foreach_add_(step_list, 1);
    std::vector<at::Tensor> no_max;
    in_cpu_optimizer = step_list[0].is_cpu();
    at::_fused_adamw_(list_of(params, n), list_of(grads, n), list_of(exp_avgs, n), list_of(exp_avg_sqs, n), no_max,
                      step_list, lr, beta1, beta2, weight_decay, eps, /*amsgrad=*/false, /*maximize=*/false);
    in_cpu_optimizer = false;
    return 0;
  } catch (const std::exception& e) {
    in_cpu_optimizer = false;
    write_error(e, err, err_len);
    return 1;
  }
}

// targets <- targets * momentum + sources * (1 - momentum), in place.
int egossl_foreach_ema(at::Tensor** targets, at::Tensor** sources, int n, double momentum, char* err, size_t err_len) {
  try {
    if (n == 0) return 0;
    auto t = list_of(targets, n);
    at::_foreach_mul_(t, momentum);
    at::_foreach_add_(t, list_of(sources, n), 1.0 - momentum);
    return 0;
  } catch (const std::exception& e) {
    write_error(e, err, err_len);
    return 1;
  }
}

// The L2 norm of each tensor, stacked into one new 1-D tensor (float64).
at::Tensor* egossl_foreach_norms(at::Tensor** tensors, int n, char* err, size_t err_len) {
  try {
    auto norms = at::_foreach_norm(list_of(tensors, n), 2);
    for (auto& t : norms) t = t.to(at::kDouble);
    return new at::Tensor(at::stack(norms));
  } catch (const std::exception& e) {
    write_error(e, err, err_len);
    return nullptr;
  }
}

// tensors[i] *= factors[i] in place, factors a 1-D tensor of n entries.
int egossl_foreach_scale(at::Tensor** tensors, int n, at::Tensor* factors, char* err, size_t err_len) {
  try {
    if (n == 0) return 0;
    auto list = list_of(tensors, n);
    auto f = factors->to(list[0].scalar_type()).unbind(0);
    at::_foreach_mul_(list, f);
    return 0;
  } catch (const std::exception& e) {
    write_error(e, err, err_len);
    return 1;
  }
}

// A copy of a 4-D tensor in channels-last (NHWC) memory order, same shape.
at::Tensor* egossl_channels_last(at::Tensor* t, char* err, size_t err_len) {
  try {
    return new at::Tensor(t->contiguous(at::MemoryFormat::ChannelsLast));
  } catch (const std::exception& e) {
    write_error(e, err, err_len);
    return nullptr;
  }
}

// Starts counting host reads of tensor values made on the calling thread;
// returns a handle for egossl_host_reads_stop.
unsigned long long egossl_host_reads_start() {
  host_reads = 0;
  auto callback = at::RecordFunctionCallback(
      [](const at::RecordFunction& fn) -> std::unique_ptr<at::ObserverContext> {
        if (!in_cpu_optimizer && std::strcmp(fn.name(), "aten::_local_scalar_dense") == 0) ++host_reads;
        return nullptr;
      });
  return at::addThreadLocalCallback(callback.needsInputs(false));
}

// Stops counting; returns the reads seen since egossl_host_reads_start.
long egossl_host_reads_stop(unsigned long long handle) {
  at::removeCallback(handle);
  return host_reads;
}

}  // extern "C"
