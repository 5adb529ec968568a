// Autocast with a chosen dtype: tch exposes libtorch's autocast on/off for
// CUDA only, and not the dtype, so bf16 (and autocast on CPU) is reached here.

#include <ATen/autocast_mode.h>

namespace {
at::DeviceType device_of(int device) { return device == 1 ? at::kCUDA : at::kCPU; }
at::ScalarType dtype_of(int dtype) { return dtype == 1 ? at::kBFloat16 : at::kHalf; }
int code_of(at::ScalarType t) { return t == at::kBFloat16 ? 1 : (t == at::kHalf ? 0 : 2); }
}  // namespace

extern "C" {

// Enables autocast for `device` (0 CPU, 1 CUDA) with `dtype` (0 fp16, 1 bf16);
// returns the previous state as enabled * 4 + dtype code (0 fp16, 1 bf16, 2 other).
int egossl_autocast_enter(int device, int dtype) {
  auto d = device_of(device);
  int previous = (at::autocast::is_autocast_enabled(d) ? 4 : 0) + code_of(at::autocast::get_autocast_dtype(d));
  at::autocast::set_autocast_dtype(d, dtype_of(dtype));
  at::autocast::set_autocast_enabled(d, true);
  at::autocast::increment_nesting();
  return previous;
}

// Restores what `egossl_autocast_enter` returned; clears the cast cache when the outermost scope ends.
void egossl_autocast_exit(int device, int previous) {
  auto d = device_of(device);
  if (at::autocast::decrement_nesting() == 0) {
    at::autocast::clear_cache();
  }
  at::autocast::set_autocast_enabled(d, previous >= 4);
  int code = previous % 4;
  if (code < 2) {
    at::autocast::set_autocast_dtype(d, dtype_of(code));
  }
}

}  // extern "C"
