// Batched sampled-data LTI loop with an input-delay ring buffer, saturation and online
// metrics: the inner loop of jaxsusp.simulate for one structure (u = K x, fixed input delay),
// written so that a block of L samples runs the whole horizon with its matrices in L1 and its
// states in registers. Exposed to JAX through the XLA FFI (jaxsusp/fastsim.py).
//
// Per sample and step k (exactly jaxsusp.simulate's order):
//   cmd_k = K x_k;  u_k = clip(cmd_{k-d}, -u_max, u_max) (0 for k < d)
//   z_k = C x_k + D_u u_k + D_w w_k;  if alive: sum_sq += z^2, peak = max|z|, n_viol += |z| > bound
//   x_{k+1} = Phi x_k + G_u u_k + G_w w_k; a non-finite or |x_i| > div_bound state marks the
//   sample diverged at k and freezes it.
// Arrays are batch-last (the sample index is the fastest axis), shapes in fastsim.py.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <thread>
#include <type_traits>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

constexpr int kBatchMultiple = 16;  // the batch is padded to this (fastsim._LANES)

template <typename T>
struct Problem {
  int64_t n, m, q, p, B, steps, d;
  bool w_per_sample;
  T u_max, div_bound;
  const T *Phi, *Gu, *Gw, *C, *Du, *Dw, *K, *w, *bounds;
  T *sum_sq, *peak;
  int32_t *n_viol, *diverged, *diverged_at;
  const T* g_ss = nullptr;  // adjoint only: cotangent of sum_sq, (p, B)
  T* dK = nullptr;          // adjoint only: d(sum_i g_ss[i] sum_sq[i]) / dK, (m, n, B)
};

// size limits of the generic (runtime-size) instantiation
constexpr int NMAX = 16, MMAX = 4, QMAX = 4, PMAX = 16;

template <typename T> struct Lanes;  // GCC vector types: L samples per value
// 64-byte values (one AVX-512 register; 16 f32 or 8 f64 lanes): wider ones spill registers
template <> struct Lanes<float> {
  static constexpr int L = 16;
  typedef float V __attribute__((vector_size(64)));
  typedef int32_t M __attribute__((vector_size(64)));
};
template <> struct Lanes<double> {
  static constexpr int L = 8;
  typedef double V __attribute__((vector_size(64)));
  typedef int64_t M __attribute__((vector_size(64)));
};

// entries (rows x cols) of a batch-last (rows, cols, B) array as lane vectors, samples b0..
template <typename T, typename V>
inline void load(const T* __restrict__ src, int rows, int cols, int64_t B, int64_t b0, V* dst) {
  constexpr int L = Lanes<T>::L;
  for (int i = 0; i < rows * cols; ++i)
    for (int l = 0; l < L; ++l) dst[i][l] = src[i * B + b0 + l];
}

// A block's sizes (NT, MT, QT, PT: compile-time sizes, 0 = runtime, up to NMAX .. PMAX;
// array bounds NA .. PA) and its matrices as lane vectors
template <typename T, int NT, int MT, int QT, int PT>
struct BlockMatrices {
  using V = typename Lanes<T>::V;
  static constexpr int NA = NT ? NT : NMAX, MA = MT ? MT : MMAX, QA = QT ? QT : QMAX,
                       PA = PT ? PT : PMAX;
  const int n, m, q, p;
  V phi[NA * NA], gu[NA * MA], gw[NA * QA], c[PA * NA], du[PA * MA], dw[PA * QA], k[MA * NA];
  BlockMatrices(const Problem<T>& P, int64_t b0)
      : n(NT ? NT : static_cast<int>(P.n)), m(MT ? MT : static_cast<int>(P.m)),
        q(QT ? QT : static_cast<int>(P.q)), p(PT ? PT : static_cast<int>(P.p)) {
    load(P.Phi, n, n, P.B, b0, phi);
    load(P.Gu, n, m, P.B, b0, gu);
    load(P.Gw, n, q, P.B, b0, gw);
    load(P.C, p, n, P.B, b0, c);
    load(P.Du, p, m, P.B, b0, du);
    load(P.Dw, p, q, P.B, b0, dw);
    load(P.K, m, n, P.B, b0, k);
  }
};

// One block of L samples over the whole horizon, one lane per sample. NT, MT, QT, PT:
// compile-time sizes (0: take them from P, up to NMAX, MMAX, QMAX, PMAX).
template <typename T, int NT, int MT, int QT, int PT>
void run_block(const Problem<T>& P, int64_t b0,
               typename Lanes<T>::V* xs = nullptr) {  // xs: states x_0 .. x_{T-1} (adjoint)
  using V = typename Lanes<T>::V;
  using M = typename Lanes<T>::M;
  using BM = BlockMatrices<T, NT, MT, QT, PT>;
  constexpr int L = Lanes<T>::L, NA = BM::NA, MA = BM::MA, QA = BM::QA, PA = BM::PA;
  const BM mats(P, b0);
  // compile-time sizes stay constants in the loops (the members are runtime values)
  const int n = NT ? NT : mats.n, m = MT ? MT : mats.m, q = QT ? QT : mats.q,
            p = PT ? PT : mats.p;
  const int64_t B = P.B, cap = P.d + 1;
  auto &phi = mats.phi, &gu = mats.gu, &gw = mats.gw, &c = mats.c, &du = mats.du,
       &dw = mats.dw, &k = mats.k;
  V bnd[PA];
  load(P.bounds, p, 1, B, b0, bnd);
  const V zero = V{} * T(0);
  V x[NA], xn[NA], u[MA], wk[QA], ss[PA], pk[PA], nv[PA];
  for (int i = 0; i < NA; ++i) x[i] = zero;
  for (int i = 0; i < PA; ++i) ss[i] = pk[i] = nv[i] = zero;
  M dead = M{} * 0;                    // all-ones lanes: diverged
  M dead_at = M{} * 0 + static_cast<typename std::remove_reference<decltype(dead[0])>::type>(P.steps);
  std::vector<V> ring(cap * m, zero);
  const V lo = zero - P.u_max, hi = zero + P.u_max, bound = zero + P.div_bound;
  for (int64_t s = 0; s < P.steps; ++s) {
    if (xs)
      for (int i = 0; i < n; ++i) xs[s * n + i] = x[i];
    V* slot = &ring[(s % cap) * m];
    for (int a = 0; a < m; ++a) {
      V acc = zero;
      for (int j = 0; j < n; ++j) acc += k[a * n + j] * x[j];
      slot[a] = acc;
    }
    if (s >= P.d) {
      const V* src = &ring[((s - P.d) % cap) * m];
      for (int a = 0; a < m; ++a) {
        V v = src[a];
        v = v < lo ? lo : v;
        u[a] = v > hi ? hi : v;
      }
    } else {
      for (int a = 0; a < m; ++a) u[a] = zero;
    }
    if (P.w_per_sample) {
      for (int r = 0; r < q; ++r)
        for (int l = 0; l < L; ++l) wk[r][l] = P.w[(s * q + r) * B + b0 + l];
    } else {
      for (int r = 0; r < q; ++r) wk[r] = zero + P.w[s * q + r];
    }
    for (int i = 0; i < (xs ? 0 : p); ++i) {  // outputs, metrics (the adjoint's pass skips)
      V acc = zero;
      for (int j = 0; j < n; ++j) acc += c[i * n + j] * x[j];
      for (int a = 0; a < m; ++a) acc += du[i * m + a] * u[a];
      for (int r = 0; r < q; ++r) acc += dw[i * q + r] * wk[r];
      const V zc = dead ? zero : acc;
      const V az = zc < zero ? -zc : zc;
      ss[i] += zc * zc;
      pk[i] = az > pk[i] ? az : pk[i];
      nv[i] += az > bnd[i] ? zero + T(1) : zero;
    }
    M ok = M{} * 0 - 1;  // NaN fails the comparison, inf exceeds the bound
    for (int i = 0; i < n; ++i) {  // state update
      V acc = zero;
      for (int j = 0; j < n; ++j) acc += phi[i * n + j] * x[j];
      for (int a = 0; a < m; ++a) acc += gu[i * m + a] * u[a];
      for (int r = 0; r < q; ++r) acc += gw[i * q + r] * wk[r];
      xn[i] = acc;
      const V ax = acc < zero ? -acc : acc;
      ok &= (ax <= bound);
    }
    const M newly = ~dead & ~ok;
    dead_at = newly ? (M{} * 0 + static_cast<typename std::remove_reference<decltype(dead[0])>::type>(s)) : dead_at;
    dead |= ~ok;
    for (int i = 0; i < n; ++i) x[i] = dead ? x[i] : xn[i];
  }
  for (int i = 0; i < p; ++i)
    for (int l = 0; l < L; ++l) {
      P.sum_sq[i * B + b0 + l] = ss[i][l];
      P.peak[i * B + b0 + l] = pk[i][l];
      P.n_viol[i * B + b0 + l] = static_cast<int32_t>(nv[i][l]);
    }
  for (int l = 0; l < L; ++l) {
    P.diverged[b0 + l] = dead[l] ? 1 : 0;
    P.diverged_at[b0 + l] = static_cast<int32_t>(dead_at[l]);
  }
}

// Reverse mode of sum_i g_ss[i] sum_sq[i] with respect to K, for one block: the forward pass
// storing every state, then the adjoint recursion backwards in time (lambda_k = dL/dx_k):
//   e_k = 2 g_ss z_k,  ubar_k = G_u' lambda_{k+1} + D_u' e_k,
//   cbar_{k-d} = ubar_k where |cmd_{k-d}| < u_max (0 where saturated),
//   lambda_k = Phi' lambda_{k+1} + C' e_k + K' cbar_k,  dK += cbar_k x_k'.
// cbar_k is produced d steps earlier in the backward sweep: a ring of d + 1 slots holds it.
// Samples that diverged get garbage here; the Python side replaces their gradient by NaN.
template <typename T, int NT, int MT, int QT, int PT>
void adjoint_block(const Problem<T>& P, int64_t b0) {
  using V = typename Lanes<T>::V;
  using BM = BlockMatrices<T, NT, MT, QT, PT>;
  constexpr int L = Lanes<T>::L, NA = BM::NA, MA = BM::MA, QA = BM::QA, PA = BM::PA;
  const BM mats(P, b0);
  // compile-time sizes stay constants in the loops (the members are runtime values)
  const int n = NT ? NT : mats.n, m = MT ? MT : mats.m, q = QT ? QT : mats.q,
            p = PT ? PT : mats.p;
  const int64_t B = P.B, cap = P.d + 1, d = P.d, steps = P.steps;
  std::vector<V> xs(steps * n);
  run_block<T, NT, MT, QT, PT>(P, b0, xs.data());
  auto &phi = mats.phi, &gu = mats.gu, &gw = mats.gw, &c = mats.c, &du = mats.du,
       &dw = mats.dw, &k = mats.k;
  V g[PA];
  load(P.g_ss, p, 1, B, b0, g);
  const V zero = V{} * T(0);
  const V lo = zero - P.u_max, hi = zero + P.u_max;
  V lam[NA], u[MA], msk[MA], wk[QA], e[PA], ub[MA], dk[MA * NA];
  // outputs whose cotangent is zero on every lane drop out of the recursion (a loss on the
  // body acceleration alone touches one row of eight)
  int rows[PA], na = 0;
  for (int i = 0; i < p; ++i) {
    bool any = false;
    for (int l = 0; l < L; ++l) any |= g[i][l] != T(0);
    if (any) rows[na++] = i;
  }
  for (int i = 0; i < n; ++i) lam[i] = zero;
  for (int i = 0; i < m * n; ++i) dk[i] = zero;
  std::vector<V> cring(cap * m, zero);
  for (int64_t s = steps - 1; s >= 0; --s) {
    const V* x = &xs[s * n];
    if (s >= d) {  // u_s = clip(K x_{s-d}) and where it is not saturated
      const V* xd = &xs[(s - d) * n];
      for (int a = 0; a < m; ++a) {
        V cmd = zero;
        for (int j = 0; j < n; ++j) cmd += k[a * n + j] * xd[j];
        const V cl = cmd < lo ? lo : (cmd > hi ? hi : cmd);
        u[a] = cl;
        msk[a] = (cmd > lo) & (cmd < hi) ? zero + T(1) : zero;
      }
    } else {
      for (int a = 0; a < m; ++a) u[a] = msk[a] = zero;
    }
    if (P.w_per_sample) {
      for (int r = 0; r < q; ++r)
        for (int l = 0; l < L; ++l) wk[r][l] = P.w[(s * q + r) * B + b0 + l];
    } else {
      for (int r = 0; r < q; ++r) wk[r] = zero + P.w[s * q + r];
    }
    for (int ii = 0; ii < na; ++ii) {
      const int i = rows[ii];
      V z = zero;
      for (int j = 0; j < n; ++j) z += c[i * n + j] * x[j];
      for (int a = 0; a < m; ++a) z += du[i * m + a] * u[a];
      for (int r = 0; r < q; ++r) z += dw[i * q + r] * wk[r];
      e[i] = T(2) * g[i] * z;
    }
    for (int a = 0; a < m; ++a) {
      V acc = zero;
      for (int i = 0; i < n; ++i) acc += gu[i * m + a] * lam[i];
      for (int ii = 0; ii < na; ++ii) acc += du[rows[ii] * m + a] * e[rows[ii]];
      ub[a] = acc * msk[a];
    }
    if (s >= d)  // cbar of the command issued at s - d
      for (int a = 0; a < m; ++a) cring[((s - d) % cap) * m + a] = ub[a];
    V cb[MA];
    for (int a = 0; a < m; ++a) cb[a] = s + d < steps ? cring[(s % cap) * m + a] : zero;
    for (int a = 0; a < m; ++a)
      for (int j = 0; j < n; ++j) dk[a * n + j] += cb[a] * x[j];
    V nl[NA];
    for (int i = 0; i < n; ++i) {
      V acc = zero;
      for (int r = 0; r < n; ++r) acc += phi[r * n + i] * lam[r];
      for (int ii = 0; ii < na; ++ii) acc += c[rows[ii] * n + i] * e[rows[ii]];
      for (int a = 0; a < m; ++a) acc += k[a * n + i] * cb[a];
      nl[i] = acc;
    }
    for (int i = 0; i < n; ++i) lam[i] = nl[i];
  }
  for (int i = 0; i < m * n; ++i)
    for (int l = 0; l < L; ++l) P.dK[i * B + b0 + l] = dk[i][l];
}

// the project's plant sizes (n, m, q, p) get fully unrolled instantiations
template <typename T, int NT, int MT, int QT, int PT>
void block(const Problem<T>& P, int64_t b0) {
  if (P.dK) return adjoint_block<T, NT, MT, QT, PT>(P, b0);
  run_block<T, NT, MT, QT, PT>(P, b0);
}

template <typename T>
void run_block_any(const Problem<T>& P, int64_t b0) {
  const auto is = [&P](int n, int m, int q, int p) {
    return P.n == n && P.m == m && P.q == q && P.p == p;
  };
  if (is(8, 2, 2, 8)) return block<T, 8, 2, 2, 8>(P, b0);   // half car
  if (is(4, 1, 1, 6)) return block<T, 4, 1, 1, 6>(P, b0);   // quarter car
  if (is(6, 1, 1, 6)) return block<T, 6, 1, 1, 6>(P, b0);   // in-wheel-motor car
  return block<T, 0, 0, 0, 0>(P, b0);
}

template <typename T>
void run(const Problem<T>& P, int64_t n_threads) {
  constexpr int L = Lanes<T>::L;
  const int64_t blocks = P.B / L;
  n_threads = std::max<int64_t>(1, std::min(n_threads, blocks));
  std::vector<std::thread> pool;
  for (int64_t t = 0; t < n_threads; ++t)
    pool.emplace_back([&P, t, n_threads, blocks] {
      for (int64_t b = t; b < blocks; b += n_threads) run_block_any(P, b * L);
    });
  for (auto& th : pool) th.join();
}

template <ffi::DataType DT>
ffi::Error Impl(ffi::Buffer<DT, 3> Phi, ffi::Buffer<DT, 3> Gu, ffi::Buffer<DT, 3> Gw,
                ffi::Buffer<DT, 3> C, ffi::Buffer<DT, 3> Du, ffi::Buffer<DT, 3> Dw,
                ffi::Buffer<DT, 3> K, ffi::AnyBuffer w, ffi::Buffer<DT, 2> bounds,
                ffi::Buffer<DT, 2> g_ss, int64_t delay_steps, double u_max, double div_bound,
                int64_t n_threads, int64_t adjoint, ffi::ResultBuffer<DT, 2> sum_sq,
                ffi::ResultBuffer<DT, 2> peak, ffi::ResultBuffer<ffi::DataType::S32, 2> n_viol,
                ffi::ResultBuffer<ffi::DataType::S32, 1> diverged,
                ffi::ResultBuffer<ffi::DataType::S32, 1> diverged_at,
                ffi::ResultBuffer<DT, 3> dK) {
  using T = ffi::NativeType<DT>;
  auto pd = Phi.dimensions(), gud = Gu.dimensions(), gwd = Gw.dimensions(),
       cd = C.dimensions(), wd = w.dimensions();
  Problem<T> P;
  P.n = pd[0];
  P.B = pd[2];
  P.m = gud[1];
  P.q = gwd[1];
  P.p = cd[0];
  P.d = delay_steps;
  if (P.B % kBatchMultiple != 0)
    return ffi::Error::InvalidArgument("batch must be a multiple of 16");
  if (delay_steps < 0) return ffi::Error::InvalidArgument("delay_steps must be >= 0");
  if (P.n > NMAX || P.m > MMAX || P.q > QMAX || P.p > PMAX)
    return ffi::Error::InvalidArgument("sizes above n 16, m 4, q 4, p 16");
  if (w.element_type() != DT) return ffi::Error::InvalidArgument("w: dtype mismatch");
  if (wd.size() == 3) {
    P.w_per_sample = true;
  } else if (wd.size() == 2) {
    P.w_per_sample = false;
  } else {
    return ffi::Error::InvalidArgument("w must be (T, q) or (T, q, B)");
  }
  P.steps = wd[0];
  P.u_max = static_cast<T>(u_max);
  P.div_bound = static_cast<T>(div_bound);
  P.Phi = Phi.typed_data();
  P.Gu = Gu.typed_data();
  P.Gw = Gw.typed_data();
  P.C = C.typed_data();
  P.Du = Du.typed_data();
  P.Dw = Dw.typed_data();
  P.K = K.typed_data();
  P.w = reinterpret_cast<const T*>(w.untyped_data());
  P.bounds = bounds.typed_data();
  P.sum_sq = sum_sq->typed_data();
  P.peak = peak->typed_data();
  P.n_viol = n_viol->typed_data();
  P.diverged = diverged->typed_data();
  P.diverged_at = diverged_at->typed_data();
  P.g_ss = g_ss.typed_data();
  std::fill(dK->typed_data(), dK->typed_data() + P.m * P.n * P.B, T(0));
  P.dK = adjoint ? dK->typed_data() : nullptr;
  run(P, n_threads);
  return ffi::Error::Success();
}

#define JAXSUSP_BIND(DT)                                  \
  ffi::Ffi::Bind()                                        \
      .Arg<ffi::Buffer<DT, 3>>()                          \
      .Arg<ffi::Buffer<DT, 3>>()                          \
      .Arg<ffi::Buffer<DT, 3>>()                          \
      .Arg<ffi::Buffer<DT, 3>>()                          \
      .Arg<ffi::Buffer<DT, 3>>()                          \
      .Arg<ffi::Buffer<DT, 3>>()                          \
      .Arg<ffi::Buffer<DT, 3>>()                          \
      .Arg<ffi::AnyBuffer>()                              \
      .Arg<ffi::Buffer<DT, 2>>()                          \
      .Arg<ffi::Buffer<DT, 2>>()                          \
      .Attr<int64_t>("delay_steps")                       \
      .Attr<double>("u_max")                              \
      .Attr<double>("div_bound")                          \
      .Attr<int64_t>("n_threads")                         \
      .Attr<int64_t>("adjoint")                           \
      .Ret<ffi::Buffer<DT, 2>>()                          \
      .Ret<ffi::Buffer<DT, 2>>()                          \
      .Ret<ffi::Buffer<ffi::DataType::S32, 2>>()          \
      .Ret<ffi::Buffer<ffi::DataType::S32, 1>>()          \
      .Ret<ffi::Buffer<ffi::DataType::S32, 1>>()          \
      .Ret<ffi::Buffer<DT, 3>>()

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(LtiSimF32, Impl<ffi::DataType::F32>,
                              JAXSUSP_BIND(ffi::DataType::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(LtiSimF64, Impl<ffi::DataType::F64>,
                              JAXSUSP_BIND(ffi::DataType::F64));
