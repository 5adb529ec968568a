// Minimal stand-in for gloo's context.h: the torch wheel ships no gloo
// headers, and ProcessGroupGloo.hpp only holds gloo objects by pointer.
// Declarations only; the definitions live in libtorch_cpu.
#pragma once
#include <chrono>

namespace gloo {
class Context {
 public:
  void setTimeout(std::chrono::milliseconds timeout);
};
} // namespace gloo
