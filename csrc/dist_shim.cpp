// The C ABI egossl's Rust code uses to reach torch's own c10d: a TCPStore
// for rendezvous (hosted by rank 0, or by torchrun's agent) and a
// ProcessGroupGloo (CPU) or, where build.rs found NCCL's and CUDA's headers
// in the wheel (USE_C10D_NCCL), a ProcessGroupNCCL for collectives. Every
// call catches C++ exceptions and returns their text, so none crosses into
// Rust.

#include <torch/csrc/distributed/c10d/PrefixStore.hpp>
#include <torch/csrc/distributed/c10d/ProcessGroupGloo.hpp>
#include <torch/csrc/distributed/c10d/TCPStore.hpp>
#ifdef USE_C10D_NCCL
#include <torch/csrc/distributed/c10d/ProcessGroupNCCL.hpp>
#endif

#include <cstring>
#include <string>
#include <vector>

// ProcessGroupGloo is allocated here, so its size must be libtorch's.
static_assert(sizeof(c10d::ProcessGroupGloo) == 488, "ProcessGroupGloo layout differs from libtorch 2.13's");
static_assert(sizeof(c10d::ProcessGroupGloo::Options) == 184, "ProcessGroupGloo::Options layout differs from libtorch 2.13's");

struct egossl_group {
  c10::intrusive_ptr<c10d::Store> store;
  c10::intrusive_ptr<c10d::Backend> pg;
  std::chrono::milliseconds timeout;
};

static void write_error(const std::exception& e, char* err, size_t len) {
  if (err && len > 0) {
    std::strncpy(err, e.what(), len - 1);
    err[len - 1] = '\0';
  }
}

extern "C" {

// host/port: the TCPStore; host_store: this process hosts it (rank 0 without
// torchrun's agent store); prefix: key prefix ("" for none); device_host: the
// address Gloo binds (empty: resolve this machine's hostname); iface: a
// network interface name instead (GLOO_SOCKET_IFNAME), or empty; nccl: NCCL
// instead of Gloo (CUDA tensors; device_host and iface then unused).
egossl_group* egossl_group_new(const char* host, int port, int rank, int world, bool host_store, const char* prefix,
                               const char* device_host, const char* iface, long timeout_ms, bool nccl, char* err,
                               size_t err_len) {
  try {
    auto timeout = std::chrono::milliseconds(timeout_ms);
    c10d::TCPStoreOptions opts;
    opts.port = static_cast<std::uint16_t>(port);
    opts.isServer = host_store;
    opts.numWorkers = world;
    opts.waitWorkers = true;  // every rank checks in; the host waits for all
    opts.timeout = timeout;
    c10::intrusive_ptr<c10d::Store> store = c10::make_intrusive<c10d::TCPStore>(host, opts);
    if (prefix && std::strlen(prefix) > 0) {
      store = c10::make_intrusive<c10d::PrefixStore>(prefix, store);
    }
    if (nccl) {
#ifdef USE_C10D_NCCL
      auto options = c10d::ProcessGroupNCCL::Options::create();
      options->timeout = timeout;
      c10::intrusive_ptr<c10d::Backend> pg = c10::make_intrusive<c10d::ProcessGroupNCCL>(store, rank, world, options);
      return new egossl_group{store, pg, timeout};
#else
      throw std::runtime_error("this egossl build has no NCCL (its libtorch wheel lacks NCCL or CUDA headers); use Gloo");
#endif
    }
    auto options = c10d::ProcessGroupGloo::Options::create(timeout);
    if (iface && std::strlen(iface) > 0) {
      options->devices.push_back(c10d::ProcessGroupGloo::createDeviceForInterface(iface));
    } else if (device_host && std::strlen(device_host) > 0) {
      options->devices.push_back(c10d::ProcessGroupGloo::createDeviceForHostname(device_host));
    } else {
      options->devices.push_back(c10d::ProcessGroupGloo::createDefaultDevice());
    }
    c10::intrusive_ptr<c10d::Backend> pg = c10::make_intrusive<c10d::ProcessGroupGloo>(store, rank, world, options);
    return new egossl_group{store, pg, timeout};
  } catch (const std::exception& e) {
    write_error(e, err, err_len);
    return nullptr;
  }
}

// Sums the tensors in place across ranks, as one coalesced collective
// (dense, contiguous, same device and dtype).
int egossl_group_allreduce_sum(egossl_group* g, torch::Tensor** tensors, int n, char* err, size_t err_len) {
  try {
    std::vector<at::Tensor> list;
    list.reserve(n);
    for (int i = 0; i < n; ++i) list.push_back(*tensors[i]);
    c10d::AllreduceCoalescedOptions opts;
    opts.timeout = g->timeout;
    auto work = n == 1 ? g->pg->allreduce(list, opts) : g->pg->allreduce_coalesced(list, opts);
    work->wait(g->timeout);
    return 0;
  } catch (const std::exception& e) {
    write_error(e, err, err_len);
    return 1;
  }
}

// Copies rank `root`'s tensors into every other rank's, in place.
int egossl_group_broadcast(egossl_group* g, torch::Tensor** tensors, int n, int root, char* err, size_t err_len) {
  try {
    for (int i = 0; i < n; ++i) {
      std::vector<at::Tensor> one{*tensors[i]};
      c10d::BroadcastOptions opts;
      opts.rootRank = root;
      opts.timeout = g->timeout;
      g->pg->broadcast(one, opts)->wait(g->timeout);
    }
    return 0;
  } catch (const std::exception& e) {
    write_error(e, err, err_len);
    return 1;
  }
}

int egossl_group_barrier(egossl_group* g, char* err, size_t err_len) {
  try {
    c10d::BarrierOptions opts;
    opts.timeout = g->timeout;
    g->pg->barrier(opts)->wait(g->timeout);
    return 0;
  } catch (const std::exception& e) {
    write_error(e, err, err_len);
    return 1;
  }
}

// 1 when this build carries ProcessGroupNCCL.
int egossl_group_has_nccl() {
#ifdef USE_C10D_NCCL
  return 1;
#else
  return 0;
#endif
}

void egossl_group_free(egossl_group* g) {
  try {
    delete g;
  } catch (...) {
  }
}

}  // extern "C"
