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

namespace ffi = xla::ffi;

namespace {

#if defined(__AVX512F__)
constexpr int kKeys = 16;
#elif defined(__AVX__)
constexpr int kKeys = 8;
#else
constexpr int kKeys = 4;
#endif
typedef uint32_t U __attribute__((vector_size(4 * kKeys)));

inline U rotl(U v, int r) { return (v << r) | (v >> (32 - r)); }

inline void rounds(U& x0, U& x1, const int (&rot)[4]) {
  for (int r : rot) {
    x0 += x1;
    x1 = rotl(x1, r);
    x1 ^= x0;
  }
}

// threefry2x32 of counters (hi, lo) under keys (a, b), kKeys keys side by side
inline void hash(U a, U b, U hi, U lo, U& o0, U& o1) {
  static constexpr int r0[4] = {13, 15, 26, 6}, r1[4] = {17, 29, 16, 24};
  const U ks[3] = {a, b, a ^ b ^ 0x1BD11BDAu};
  U x0 = hi + a, x1 = lo + b;
  for (int i = 0; i < 5; ++i) {  // five groups of four rounds, each closed by a key injection
    rounds(x0, x1, i % 2 ? r1 : r0);
    x0 += ks[(i + 1) % 3];
    x1 += ks[(i + 2) % 3] + static_cast<uint32_t>(i + 1);
  }
  o0 = x0;
  o1 = x1;
}

// the CPUs this process may run on, one thread per 65536 numbers at least
inline int64_t usable_threads(int64_t work) {
  int64_t hw = std::max(1u, std::thread::hardware_concurrency());
#if defined(__linux__)
  cpu_set_t cs;
  if (sched_getaffinity(0, sizeof cs, &cs) == 0) hw = std::max(1, CPU_COUNT(&cs));
#endif
  return std::max<int64_t>(1, std::min<int64_t>(hw, work / (1 << 16)));
}

typedef uint64_t U64 __attribute__((vector_size(8 * kKeys)));
typedef float F32 __attribute__((vector_size(4 * kKeys)));
typedef double F64 __attribute__((vector_size(8 * kKeys)));

// jax.random.uniform(key, shape, T) on [0, 1) from the hash's words: the top mantissa bits of
// the draw in a float of [1, 2), minus 1 (exact), as jax.random makes it
inline F32 uniform(U o0, U o1, float) {
  const U m = ((o0 ^ o1) >> 9) | 0x3f800000u;
  F32 f;
  std::memcpy(&f, &m, sizeof f);
  return f - 1.0f;
}

inline F64 uniform(U o0, U o1, double) {
  U64 h, l;
  for (int i = 0; i < kKeys; ++i) {
    h[i] = o0[i];
    l[i] = o1[i];
  }
  const U64 m = (((h << 32) | l) >> 12) | 0x3ff0000000000000ull;
  F64 f;
  std::memcpy(&f, &m, sizeof f);
  return f - 1.0;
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

}  // namespace

// (aliases: a comma inside the handler macro's arguments would split them)
using Keys = ffi::Buffer<ffi::DataType::U32, 2>;
using OutF32 = ffi::Buffer<ffi::DataType::F32, 2>;
using OutF64 = ffi::Buffer<ffi::DataType::F64, 2>;
using OutBool = ffi::Buffer<ffi::DataType::PRED, 2>;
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
