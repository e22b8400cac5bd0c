// The random bits of jax.random (threefry2x32 with JAX's partitionable counters) for many
// keys at once, vectorised over keys: jaxsusp.delays draws per-step network delays with it
// (two streams of n_steps x B numbers for a Bernoulli delay), bit for bit the numbers
// jax.random.bits gives for each key, which XLA's CPU backend computes about ten times more
// slowly (a rolled loop of five iterations per element, not vectorised).
//
// For key k (words key[k, 0], key[k, 1]) and counter t (0 <= t < n), JAX's counter pair is
// (t >> 32, t & 0xffffffff) and the hash returns two words (b1, b2); 32-bit draws are
// b1 ^ b2, 64-bit draws (b1 << 32) | b2, made into uniform floats (and Bernoulli draws) as
// jax.random.uniform (jax.random.bernoulli) makes them. The output is time-major: out[t, k].
#include <algorithm>
#include <cstdint>
#include <cstring>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

#if defined(__linux__)
#include <sched.h>
#endif

#include "threefry.h"

namespace ffi = xla::ffi;
using namespace jaxsusp_rng;

namespace {

// the CPUs this process may run on, one thread per 65536 numbers at least
inline int64_t usable_threads(int64_t work) {
  int64_t hw = std::max(1u, std::thread::hardware_concurrency());
#if defined(__linux__)
  cpu_set_t cs;
  if (sched_getaffinity(0, sizeof cs, &cs) == 0) hw = std::max(1, CPU_COUNT(&cs));
#endif
  return std::max<int64_t>(1, std::min<int64_t>(hw, work / (1 << 16)));
}

// out[t, k] for t < n and every key: the uniform draw (B = false) or uniform < p (B = true,
// jax.random.bernoulli), in the precision of T
template <typename T, bool B, typename O>
ffi::Error Draw(ffi::Buffer<ffi::DataType::U32, 2> keys, int64_t n, double p, O* out) {
  const auto kd = keys.dimensions();
  if (kd.size() != 2 || kd[1] != 2) return ffi::Error::InvalidArgument("keys must be (N, 2)");
  const int64_t N = kd[0], Np = (N + kKeys - 1) / kKeys * kKeys;
  const uint32_t* kw = keys.typed_data();
  std::vector<uint32_t> ka(Np), kb(Np);  // the key words, padded by repeating the last key
  for (int64_t k = 0; k < Np; ++k) {
    const int64_t j = std::min(k, N - 1);
    ka[k] = kw[2 * j];
    kb[k] = kw[2 * j + 1];
  }
  const T pt = static_cast<T>(p);
  const int64_t n_threads = usable_threads(n * N);
  std::vector<std::thread> pool;
  for (int64_t th = 0; th < n_threads; ++th)
    pool.emplace_back([&, th] {
      const int64_t t0 = n * th / n_threads, t1 = n * (th + 1) / n_threads;
      // counter outside, keys inside: each step's row of the output is written in order
      for (int64_t t = t0; t < t1; ++t) {
        const U hi = U{} + static_cast<uint32_t>(static_cast<uint64_t>(t) >> 32);
        const U lo = U{} + static_cast<uint32_t>(t);
        O* row = out + t * N;
        for (int64_t k0 = 0; k0 < Np; k0 += kKeys) {
          U a, b, o0, o1;
          std::memcpy(&a, &ka[k0], sizeof(U));
          std::memcpy(&b, &kb[k0], sizeof(U));
          hash(a, b, hi, lo, o0, o1);
          const auto u = uniform(o0, o1, T());
          const int64_t lanes = std::min<int64_t>(kKeys, N - k0);
          if constexpr (B) {
            for (int64_t l = 0; l < lanes; ++l) row[k0 + l] = u[l] < pt;
          } else {
            std::memcpy(row + k0, &u, lanes * sizeof(O));
          }
        }
      }
    });
  for (auto& t : pool) t.join();
  return ffi::Error::Success();
}

ffi::Error Uniform32(ffi::Buffer<ffi::DataType::U32, 2> keys, int64_t n,
                     ffi::ResultBuffer<ffi::DataType::F32, 2> out) {
  return Draw<float, false>(keys, n, 0.0, out->typed_data());
}

ffi::Error Uniform64(ffi::Buffer<ffi::DataType::U32, 2> keys, int64_t n,
                     ffi::ResultBuffer<ffi::DataType::F64, 2> out) {
  return Draw<double, false>(keys, n, 0.0, out->typed_data());
}

ffi::Error Bernoulli32(ffi::Buffer<ffi::DataType::U32, 2> keys, int64_t n, double p,
                       ffi::ResultBuffer<ffi::DataType::PRED, 2> out) {
  return Draw<float, true>(keys, n, p, out->typed_data());
}

ffi::Error Bernoulli64(ffi::Buffer<ffi::DataType::U32, 2> keys, int64_t n, double p,
                       ffi::ResultBuffer<ffi::DataType::PRED, 2> out) {
  return Draw<double, true>(keys, n, p, out->typed_data());
}

// delay offsets [steps] of a BernoulliTwoInterval per sample: keys (N, 4) (each sample's
// split keys), out (n, N) int32 for steps 0 .. n - 1 (update s / every): what the loop in
// lti_sim.cc generates as it goes, for the paths that need the array
ffi::Error Offsets(ffi::Buffer<ffi::DataType::U32, 2> keys, int64_t n, int64_t every,
                   double beta, double phi_l, double phi_u, double dt,
                   ffi::ResultBuffer<ffi::DataType::S32, 2> out) {
  const auto kd = keys.dimensions();
  if (kd.size() != 2 || kd[1] != 4) return ffi::Error::InvalidArgument("keys must be (N, 4)");
  if (every < 1) return ffi::Error::InvalidArgument("every must be >= 1");
  const int64_t N = kd[0];
  const uint32_t* kw = keys.typed_data();
  int32_t* o = out->typed_data();
  const int64_t n_threads = usable_threads(n * N);
  std::vector<std::thread> pool;
  for (int64_t th = 0; th < n_threads; ++th)
    pool.emplace_back([&, th] {
      const uint32_t* rows[kKeys];
      for (int64_t s = n * th / n_threads; s < n * (th + 1) / n_threads; ++s)
        for (int64_t k0 = 0; k0 < N; k0 += kKeys) {
          const int count = static_cast<int>(std::min<int64_t>(kKeys, N - k0));
          for (int i = 0; i < count; ++i) rows[i] = kw + 4 * (k0 + i);
          bernoulli_steps(SampleKeys(rows, count), count, static_cast<uint64_t>(s / every), beta,
                          phi_l, phi_u, dt, o + s * N + k0);
        }
    });
  for (auto& t : pool) t.join();
  return ffi::Error::Success();
}

}  // namespace

// (aliases: a comma inside the handler macro's arguments would split them)
using Keys = ffi::Buffer<ffi::DataType::U32, 2>;
using OutF32 = ffi::Buffer<ffi::DataType::F32, 2>;
using OutF64 = ffi::Buffer<ffi::DataType::F64, 2>;
using OutBool = ffi::Buffer<ffi::DataType::PRED, 2>;
using OutS32 = ffi::Buffer<ffi::DataType::S32, 2>;
XLA_FFI_DEFINE_HANDLER_SYMBOL(ThreefryUniform32, Uniform32,
                              ffi::Ffi::Bind().Arg<Keys>().Attr<int64_t>("n").Ret<OutF32>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(ThreefryUniform64, Uniform64,
                              ffi::Ffi::Bind().Arg<Keys>().Attr<int64_t>("n").Ret<OutF64>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(ThreefryBernoulli32, Bernoulli32,
                              ffi::Ffi::Bind().Arg<Keys>().Attr<int64_t>("n").Attr<double>(
                                  "p").Ret<OutBool>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(ThreefryBernoulli64, Bernoulli64,
                              ffi::Ffi::Bind().Arg<Keys>().Attr<int64_t>("n").Attr<double>(
                                  "p").Ret<OutBool>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(BernoulliOffsets, Offsets,
                              ffi::Ffi::Bind()
                                  .Arg<Keys>()
                                  .Attr<int64_t>("n")
                                  .Attr<int64_t>("every")
                                  .Attr<double>("beta")
                                  .Attr<double>("phi_l")
                                  .Attr<double>("phi_u")
                                  .Attr<double>("dt")
                                  .Ret<OutS32>());
