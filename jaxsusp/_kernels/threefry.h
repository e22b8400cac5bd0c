// threefry2x32 as jax.random computes it (JAX's partitionable counters), vectorised over
// keys, and the uniform floats jax.random.uniform makes of it: shared by threefry.cc (draws
// for jaxsusp.delays) and lti_sim.cc (Bernoulli delays generated inside the loop).
#pragma once
#include <cmath>
#include <cstdint>
#include <cstring>

namespace jaxsusp_rng {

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

// The delay [steps] of jaxsusp.delays.BernoulliTwoInterval at update t for `count` samples
// (<= kKeys) whose split keys are kw[i][0 .. 3] (the Bernoulli key's two words, then the
// uniform's): seconds lo + frac (hi - lo) as in BernoulliTwoInterval._seconds, in steps,
// rounded half to even. The arithmetic is XLA's for that expression, operation for operation
// (measured bit for bit on its float64 results: one fused multiply-add, then a multiplication
// by 1 / dt), so the floats, not only the rounded steps, are the ones jaxsusp.delays makes.
// The split keys of up to kKeys samples as lane vectors (the Bernoulli key's words a, b, the
// uniform key's c, d), gathered once per block of samples
struct SampleKeys {
  U a{}, b{}, c{}, d{};
  SampleKeys() = default;
  SampleKeys(const uint32_t* const* kw, int count) {
    for (int i = 0; i < count; ++i) {
      a[i] = kw[i][0];
      b[i] = kw[i][1];
      c[i] = kw[i][2];
      d[i] = kw[i][3];
    }
  }
};

inline void bernoulli_steps(const SampleKeys& k, int count, uint64_t t, double beta,
                            double phi_l, double phi_u, double dt, int32_t* out) {
  const U hi = U{} + static_cast<uint32_t>(t >> 32), lo = U{} + static_cast<uint32_t>(t);
  U o0, o1;
  hash(k.a, k.b, hi, lo, o0, o1);
  const F64 ub = uniform(o0, o1, double());
  hash(k.c, k.d, hi, lo, o0, o1);
  const F64 ur = uniform(o0, o1, double());
  const F64 zero = F64{} * 0.0;
  const auto low = ub < beta;  // all-ones lanes: the lower interval
  const F64 l = low ? zero : zero + phi_l, h = low ? zero + phi_l : zero + phi_u;
  const F64 f = low ? ur : 1.0 - ur;
  const F64 width = h - l;
  const double rdt = 1.0 / dt;
  for (int i = 0; i < count; ++i)
    out[i] = static_cast<int32_t>(std::nearbyint(std::fma(f[i], width[i], l[i]) * rdt));
}

}  // namespace jaxsusp_rng
