// Batched sampled-data LTI loop with an input-delay ring buffer, saturation, actuator
// effectiveness and online metrics: the inner loop of jaxsusp.simulate for every linear plant
// with a static linear controller (jaxsusp/fastsim.py), written so that a block of L samples
// runs the whole horizon with its matrices in L1 and its states in vector registers.
// Exposed to JAX through the XLA FFI.
//
// Per sample and step k (exactly jaxsusp.simulate's order):
//   cmd_k = K x_k;  u_k = eff * clip(cmd_{k-d_k}, -u_max, u_max) (0 for k < d_k)
//   z_k = C x_k + D_u u_k + D_w w_k;  if alive: sum_sq += z^2, peak = max|z|, n_viol += |z| > bound
//   x_{k+1} = Phi x_k + G_u u_k + G_w w_k (+ G_d x_{k-e_k}); a non-finite or |x_i| > div_bound
//   state marks the sample diverged at k and freezes it.
// The delay d_k is one number for the batch (delay_steps >= 0) or read per sample from an
// int32 array (delay_steps = -1): (B,) fixed per sample, or (T, B) per step (time-varying and
// stochastic delays, drawn by jax.random on the Python side), or generated as the loop runs
// (delay_steps = -3: a Bernoulli delay per sample, from each sample's jax.random keys with
// the arithmetic of jaxsusp.delays, threefry.h).
// A state delay e_k (st_delay_steps >= 0 for the batch, -1 per sample from soff, -2 none)
// reads a ring of states whose history before t = 0 is x0 (jaxsusp.simulate's ring buffer).
// With growth = 1 a probe (the same loop from x0 + eps*(+1, -1, ...), not frozen) runs beside
// it and the peak separation per window of the last half of the horizon is returned (the
// growth test of jaxsusp.stability).
// Matrices are batch-last (the sample index is the fastest axis) and padded to whole blocks;
// per-sample disturbances are batch-first (B_real, T, q) and delay offsets (B_real,) or
// (T, B_real), as the caller has them: the padding lanes repeat the last sample (no copy of
// the large arrays). Shapes in fastsim.py.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <string>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"
#include "threefry.h"

#if defined(__linux__)
#include <sched.h>
#endif

namespace ffi = xla::ffi;

// The vector width follows the machine the kernel is compiled for (-march=native): one
// register per lane vector, so the states stay in registers (a 64-byte type on an AVX2
// machine is split in two and spills).
#if defined(__AVX512F__)
#define JAXSUSP_VBYTES 64
#elif defined(__AVX__)
#define JAXSUSP_VBYTES 32
#else  // SSE2, NEON (128-bit)
#define JAXSUSP_VBYTES 16
#endif

namespace {

constexpr int kBatchMultiple = 16;  // the batch is padded to this (fastsim._PAD)

template <typename T>
struct Problem {
  int64_t n, m, q, p, B, steps, d, cap;  // d: uniform delay in steps, -1: per sample (off)
  int64_t Br;                            // the real batch (B is padded to whole blocks)
  int64_t off_tstride;                   // 0: off is (Br,), Br: off is (T, Br)
  // d = -3: the Bernoulli delay generated per step from gkeys (Br, 4)
  const uint32_t* gkeys = nullptr;
  double g_beta = 0, g_lo = 0, g_hi = 0, g_dt = 1;
  int64_t g_every = 1;
  int64_t sd = -2, scap = 1, soff_tstride = 0;  // the state delay, as d, cap, off_tstride
  bool st = false;                              // a state delay (G_d x_{k-e_k})
  bool w_per_sample, growth;
  int64_t g_start, g_len, n_win;
  T div_bound, eps;
  const T *Phi, *Gu, *Gw, *C, *Du, *Dw, *K, *w, *bounds, *umax, *eff, *x0;
  const int32_t* off;
  const T* Gd = nullptr;        // (n, n, B) with a state delay
  const int32_t* soff = nullptr;  // (B,) or (T, B) state-delay offsets (sd = -1)
  T *sum_sq, *peak, *win;
  int32_t *n_viol, *diverged, *diverged_at;
  const T* g_ss = nullptr;  // adjoint only: cotangent of sum_sq, (p, B)
  const T* g_pk = nullptr;  // adjoint only: cotangent of peak, (p, B)
  T* dK = nullptr;          // adjoint only: d(sum_i g_ss[i] sum_sq[i]) / dK, (m, n, B)
};

// size limits of the generic (runtime-size) instantiation
constexpr int NMAX = 16, MMAX = 4, QMAX = 4, PMAX = 16;

template <typename T> struct Lanes {  // GCC vector types: L samples per value
  static constexpr int L = JAXSUSP_VBYTES / sizeof(T);
  typedef T V __attribute__((vector_size(JAXSUSP_VBYTES)));
  typedef typename std::conditional<sizeof(T) == 4, int32_t, int64_t>::type I;
  typedef I M __attribute__((vector_size(JAXSUSP_VBYTES)));
};

// entries (rows x cols) of a batch-last (rows, cols, B) array as lane vectors, samples b0..
template <typename T, typename V>
inline void load(const T* __restrict__ src, int rows, int cols, int64_t B, int64_t b0, V* dst) {
  for (int i = 0; i < rows * cols; ++i) std::memcpy(&dst[i], src + i * B + b0, sizeof(V));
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
  V gd[NA * NA];  // loaded with a state delay only
  V umax[MA], eff[MA];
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
    load(P.umax, m, 1, P.B, b0, umax);
    load(P.eff, m, 1, P.B, b0, eff);
    if (P.st) load(P.Gd, n, n, P.B, b0, gd);
  }
};

// the sample of lane l of the block at b0 in the unpadded per-sample arrays
template <typename T>
inline int64_t lane(const Problem<T>& P, int64_t b0, int l) {
  return std::min<int64_t>(b0 + l, P.Br - 1);
}

// The generated delay's keys of one block's lanes (d = -3), in chunks of kKeys lanes
template <typename T>
struct BlockKeys {
  static constexpr int L = Lanes<T>::L, C = (L + jaxsusp_rng::kKeys - 1) / jaxsusp_rng::kKeys;
  jaxsusp_rng::SampleKeys chunk[C];
  BlockKeys(const Problem<T>& P, int64_t b0) {
    if (P.d != -3) return;
    for (int c = 0; c < C; ++c) {
      const uint32_t* rows[jaxsusp_rng::kKeys];
      const int count = std::min(jaxsusp_rng::kKeys, L - c * jaxsusp_rng::kKeys);
      for (int i = 0; i < count; ++i)
        rows[i] = P.gkeys + 4 * lane(P, b0, c * jaxsusp_rng::kKeys + i);
      chunk[c] = jaxsusp_rng::SampleKeys(rows, count);
    }
  }
};

// The input-delay offsets of the block's lanes at step s (d < 0): read from off, or generated
template <typename T>
inline void step_offsets(const Problem<T>& P, const BlockKeys<T>& keys, int64_t s, int64_t b0,
                         int32_t* ol) {
  constexpr int L = Lanes<T>::L;
  if (P.d == -3) {
    constexpr int K = jaxsusp_rng::kKeys;
    for (int c = 0; c < BlockKeys<T>::C; ++c)
      jaxsusp_rng::bernoulli_steps(keys.chunk[c], std::min(K, L - c * K),
                                   static_cast<uint64_t>(s / P.g_every), P.g_beta, P.g_lo,
                                   P.g_hi, P.g_dt, ol + c * K);
    return;
  }
  const int32_t* o = P.off + s * P.off_tstride;
  for (int l = 0; l < L; ++l) ol[l] = o[lane(P, b0, l)];
}

// The delayed command of every lane: cmd_{s - d} (0 before t = 0) into ud[0..m), from a ring
// of cap slots of m lane vectors (slot of command j: j % cap); ol: the lanes' offsets (d < 0).
template <typename T, typename V>
inline void read_delayed(const Problem<T>& P, const V* ring, int m, int64_t s, const int32_t* ol,
                         V* ud) {
  constexpr int L = Lanes<T>::L;
  const V zero = V{} * T(0);
  if (P.d >= 0) {
    if (s >= P.d) {
      const V* src = &ring[((s - P.d) % P.cap) * m];
      for (int a = 0; a < m; ++a) ud[a] = src[a];
    } else {
      for (int a = 0; a < m; ++a) ud[a] = zero;
    }
    return;
  }
  for (int a = 0; a < m; ++a) ud[a] = zero;
  for (int l = 0; l < L; ++l) {
    const int64_t j = s - ol[l];
    if (j < 0) continue;
    const V* src = &ring[(j % P.cap) * m];
    for (int a = 0; a < m; ++a) ud[a][l] = src[a][l];
  }
}

// The delayed state of every lane, x_{s - e} into xd[0..n), from a ring of scap slots of n
// lane vectors filled with x0 at the start: a read before t = 0 lands on a slot not yet
// written (scap > e), so it is the history x0, as in jaxsusp.simulate.
template <typename T, typename V>
inline void read_state(const Problem<T>& P, const V* ring, int n, int64_t s, int64_t b0,
                       V* xd) {
  constexpr int L = Lanes<T>::L;
  const int64_t cap = P.scap;
  if (P.sd >= 0) {
    const V* src = &ring[(((s - P.sd) % cap + cap) % cap) * n];
    for (int i = 0; i < n; ++i) xd[i] = src[i];
    return;
  }
  const int32_t* o = P.soff + s * P.soff_tstride;
  for (int l = 0; l < L; ++l) {
    const V* src = &ring[(((s - o[lane(P, b0, l)]) % cap + cap) % cap) * n];
    for (int i = 0; i < n; ++i) xd[i][l] = src[i][l];
  }
}

// u = eff * clip(ud, -u_max, u_max), m lane vectors
template <typename V>
inline void actuate(const V* ud, const V* umax, const V* eff, int m, V* u) {
  for (int a = 0; a < m; ++a) {
    const V lo = -umax[a], hi = umax[a];
    const V v = ud[a] < lo ? lo : ud[a];
    u[a] = eff[a] * (v > hi ? hi : v);
  }
}

template <typename T, typename V>
inline void load_w(const Problem<T>& P, int q, int64_t s, int64_t b0, V* wk) {
  const V zero = V{} * T(0);
  if (P.w_per_sample) {  // (Br, T, q): one row per lane, read in order along time
    constexpr int L = Lanes<T>::L;
    for (int l = 0; l < L; ++l) {
      const T* src = P.w + (lane(P, b0, l) * P.steps + s) * q;
      for (int r = 0; r < q; ++r) wk[r][l] = src[r];
    }
  } else {
    for (int r = 0; r < q; ++r) wk[r] = zero + P.w[s * q + r];
  }
}

// y = A x for a (rows x cols) block of lane vectors, the column loop outside: every row is
// its own accumulation chain, so rows of one product are in flight together instead of one
// chain of dependent FMAs per row (the latency bound of a single 8-lane register per value).
// The summation order over columns is the same as row by row.
template <typename V>
inline void matvec_rows(const V* A, const V* x, int rows, int cols, V* y) {
  for (int i = 0; i < rows; ++i) y[i] = A[i * cols] * x[0];
  for (int j = 1; j < cols; ++j)
    for (int i = 0; i < rows; ++i) y[i] += A[i * cols + j] * x[j];
}

template <typename V>
inline void add_matvec_rows(const V* A, const V* x, int rows, int cols, V* y) {
  for (int j = 0; j < cols; ++j)
    for (int i = 0; i < rows; ++i) y[i] += A[i * cols + j] * x[j];
}

// xn += G_d x_{s - e_s}: push x_s into the state ring, then read the delayed state (e_s = 0:
// x_s itself)
template <typename T, typename V>
inline void add_delayed_state(const Problem<T>& P, const V* gd, const V* x, V* ring, int n,
                              int64_t s, int64_t b0, V* xn) {
  std::memcpy(&ring[(s % P.scap) * n], x, n * sizeof(V));
  V xd[NMAX];
  read_state(P, ring, n, s, b0, xd);
  add_matvec_rows(gd, xd, n, n, xn);
}

// What the adjoint needs of the forward pass, per step: the state, the delayed command before
// saturation and where it was not saturated (1) or saturated (0); per output the step at
// which its peak was (first) reached.
template <typename V, typename M>
struct Tape {
  V* x;     // (steps, n)
  V* ud;    // (steps, m)
  V* msk;   // (steps, m)
  M* kmax;  // (p,)
  const int* peak_rows;  // the outputs whose peak has a non-zero cotangent
  int n_peak_rows;
};

// One block of L samples over the whole horizon, one lane per sample. NT, MT, QT, PT:
// compile-time sizes (0: take them from P, up to NMAX, MMAX, QMAX, PMAX); G: run the probe.
template <typename T, int NT, int MT, int QT, int PT, bool G>
void run_block(const Problem<T>& P, int64_t b0,
               Tape<typename Lanes<T>::V, typename Lanes<T>::M>* tape = nullptr) {
  using V = typename Lanes<T>::V;
  using M = typename Lanes<T>::M;
  using I = typename Lanes<T>::I;
  using BM = BlockMatrices<T, NT, MT, QT, PT>;
  constexpr int L = Lanes<T>::L, NA = BM::NA, MA = BM::MA, QA = BM::QA, PA = BM::PA;
  const BM mats(P, b0);
  // compile-time sizes stay constants in the loops (the members are runtime values)
  const int n = NT ? NT : mats.n, m = MT ? MT : mats.m, q = QT ? QT : mats.q,
            p = PT ? PT : mats.p;
  const int64_t B = P.B, cap = P.cap;
  auto &phi = mats.phi, &gu = mats.gu, &gw = mats.gw, &c = mats.c, &du = mats.du,
       &dw = mats.dw, &k = mats.k, &umax = mats.umax, &eff = mats.eff, &gd = mats.gd;
  V bnd[PA];
  load(P.bounds, p, 1, B, b0, bnd);
  const V zero = V{} * T(0);
  V x[NA], xn[NA], u[MA], ud[MA], wk[QA], ss[PA], pk[PA], nv[PA];
  M kmax[PA];
  load(P.x0, n, 1, B, b0, x);
  for (int i = 0; i < PA; ++i) ss[i] = pk[i] = nv[i] = zero;
  for (int i = 0; i < PA; ++i) kmax[i] = M{} * 0;
  M dead = M{} * 0;  // all-ones lanes: diverged
  M dead_at = M{} * 0 + static_cast<I>(P.steps);
  std::vector<V> ring(cap * m, zero);
  const BlockKeys<T> gkeys(P, b0);
  // the state ring (a state delay): every slot x0, the history before t = 0
  std::vector<V> xring(P.st ? P.scap * n : 0);
  for (int64_t j = 0; j < (P.st ? P.scap : 0); ++j)
    for (int i = 0; i < n; ++i) xring[j * n + i] = x[i];
  const V bound = zero + P.div_bound;
  // the probe (G): its own state and command ring; the peak separation per window
  V x2[NA], x2n[NA];
  std::vector<V> ring2(G ? cap * m : 0, zero);
  std::vector<V> win(G ? P.n_win : 0, zero);
  if (G)
    for (int i = 0; i < n; ++i) x2[i] = x[i] + (i % 2 == 0 ? P.eps : -P.eps);
  std::vector<V> xring2(G && P.st ? P.scap * n : 0);
  for (int64_t j = 0; j < (G && P.st ? P.scap : 0); ++j)
    for (int i = 0; i < n; ++i) xring2[j * n + i] = x2[i];
  for (int64_t s = 0; s < P.steps; ++s) {
    V* slot = &ring[(s % cap) * m];
    matvec_rows(k, x, m, n, slot);
    int32_t ol[L];
    if (P.d < 0) step_offsets(P, gkeys, s, b0, ol);
    read_delayed(P, ring.data(), m, s, ol, ud);
    actuate(ud, umax, eff, m, u);
    load_w(P, q, s, b0, wk);
    if (tape) {
      for (int i = 0; i < n; ++i) tape->x[s * n + i] = x[i];
      for (int a = 0; a < m; ++a) {
        tape->ud[s * m + a] = ud[a];
        tape->msk[s * m + a] = (ud[a] > zero - umax[a]) & (ud[a] < umax[a]) ? zero + T(1) : zero;
      }
    }
    if (!tape) {  // outputs, metrics
      V zs[PA];
      matvec_rows(c, x, p, n, zs);
      add_matvec_rows(du, u, p, m, zs);
      add_matvec_rows(dw, wk, p, q, zs);
      for (int i = 0; i < p; ++i) {
        const V zc = dead ? zero : zs[i];
        const V az = zc < zero ? -zc : zc;
        ss[i] += zc * zc;
        pk[i] = az > pk[i] ? az : pk[i];
        nv[i] += az > bnd[i] ? zero + T(1) : zero;
      }
    } else {  // the adjoint's pass: only where the peaks of the differentiated rows occur
      for (int ii = 0; ii < tape->n_peak_rows; ++ii) {
        const int i = tape->peak_rows[ii];
        V acc = zero;
        for (int j = 0; j < n; ++j) acc += c[i * n + j] * x[j];
        for (int a = 0; a < m; ++a) acc += du[i * m + a] * u[a];
        for (int r = 0; r < q; ++r) acc += dw[i * q + r] * wk[r];
        const V zc = dead ? zero : acc;
        const V az = zc < zero ? -zc : zc;
        kmax[i] = az > pk[i] ? (M{} * 0 + static_cast<I>(s)) : kmax[i];
        pk[i] = az > pk[i] ? az : pk[i];
      }
    }
    M ok = M{} * 0 - 1;  // NaN fails the comparison, inf exceeds the bound
    matvec_rows(phi, x, n, n, xn);  // state update
    add_matvec_rows(gu, u, n, m, xn);
    add_matvec_rows(gw, wk, n, q, xn);
    if (P.st) add_delayed_state(P, gd, x, xring.data(), n, s, b0, xn);
    for (int i = 0; i < n; ++i) {
      const V ax = xn[i] < zero ? -xn[i] : xn[i];
      ok &= (ax <= bound);
    }
    const M newly = ~dead & ~ok;
    dead_at = newly ? (M{} * 0 + static_cast<I>(s)) : dead_at;
    dead |= ~ok;
    for (int i = 0; i < n; ++i) x[i] = dead ? x[i] : xn[i];
    if (G) {  // the probe's step (same w, delays, saturation), then its separation
      matvec_rows(k, x2, m, n, &ring2[(s % cap) * m]);
      V ud2[MA], u2[MA];
      read_delayed(P, ring2.data(), m, s, ol, ud2);
      actuate(ud2, umax, eff, m, u2);
      matvec_rows(phi, x2, n, n, x2n);
      add_matvec_rows(gu, u2, n, m, x2n);
      add_matvec_rows(gw, wk, n, q, x2n);
      if (P.st) add_delayed_state(P, gd, x2, xring2.data(), n, s, b0, x2n);
      V sep = zero;
      M finite = M{} * 0 - 1;
      for (int i = 0; i < n; ++i) {
        const V d = x2n[i] - x[i];
        const V ad = d < zero ? -d : d;
        finite &= (ad == ad) & (ad < zero + std::numeric_limits<T>::infinity());
        sep = ad > sep ? ad : sep;
      }
      sep = finite ? sep : zero + std::numeric_limits<T>::infinity();
      for (int i = 0; i < n; ++i) x2[i] = x2n[i];
      if (s >= P.g_start) {
        const int64_t j = std::min<int64_t>((s - P.g_start) / P.g_len, P.n_win - 1);
        win[j] = sep > win[j] ? sep : win[j];
      }
    }
  }
  if (tape)
    for (int i = 0; i < p; ++i) tape->kmax[i] = kmax[i];
  // (the adjoint's pass writes them too: its diverged flags mark the NaN gradients)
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
  if (G)
    for (int64_t j = 0; j < P.n_win; ++j) std::memcpy(P.win + j * B + b0, &win[j], sizeof(V));
}

// Reverse mode of sum_i g_ss[i] sum_sq[i] + g_pk[i] peak[i] with respect to K, for one block:
// the forward pass storing the tape, then the adjoint recursion backwards in time
// (lambda_k = dL/dx_k):
//   e_k = 2 g_ss z_k (+ g_pk sign(z_k) at the peak's step),  ubar_k = G_u' lambda_{k+1} + D_u' e_k,
//   cbar_{k-d_k} += eff ubar_k where |cmd_{k-d_k}| < u_max (0 where saturated),
//   xbar_{k-e_k} += G_d' lambda_{k+1} (a state delay),
//   lambda_k = Phi' lambda_{k+1} + C' e_k + K' cbar_k + xbar_k,  dK += cbar_k x_k'.
// Command j is read by steps j .. j + cap - 1 only, so a ring of cap slots collects cbar_j;
// once the sweep reaches step j the slot is complete, used, and cleared for command j - cap.
// The delayed states' cotangents xbar_j are collected the same way in a ring of scap slots
// (reads of the history before t = 0 are x0's, not K's: dropped).
// Samples that diverged get garbage here; the Python side replaces their gradient by NaN.
template <typename T, int NT, int MT, int QT, int PT>
void adjoint_block(const Problem<T>& P, int64_t b0) {
  using V = typename Lanes<T>::V;
  using BM = BlockMatrices<T, NT, MT, QT, PT>;
  constexpr int L = Lanes<T>::L, NA = BM::NA, MA = BM::MA, QA = BM::QA, PA = BM::PA;
  const BM mats(P, b0);
  const int n = NT ? NT : mats.n, m = MT ? MT : mats.m, q = QT ? QT : mats.q,
            p = PT ? PT : mats.p;
  const int64_t B = P.B, cap = P.cap, steps = P.steps;
  using M = typename Lanes<T>::M;
  std::vector<V> xs(steps * n), uds(steps * m), msks(steps * m);
  M kmax[PA];
  V gp[PA];
  load(P.g_pk, p, 1, B, b0, gp);
  int peak_rows[PA], n_peak = 0;
  for (int i = 0; i < p; ++i) {
    kmax[i] = M{} * 0;
    bool any = false;
    for (int l = 0; l < L; ++l) any |= gp[i][l] != T(0);
    if (any) peak_rows[n_peak++] = i;
  }
  Tape<V, M> tape{xs.data(), uds.data(), msks.data(), kmax, peak_rows, n_peak};
  run_block<T, NT, MT, QT, PT, false>(P, b0, &tape);
  auto &phi = mats.phi, &gu = mats.gu, &c = mats.c, &du = mats.du, &dw = mats.dw,
       &k = mats.k, &umax = mats.umax, &eff = mats.eff, &gd = mats.gd;
  V g[PA];
  load(P.g_ss, p, 1, B, b0, g);
  const V zero = V{} * T(0);
  V lam[NA], u[MA], wk[QA], e[PA], gc[MA], dk[MA * NA];
  // outputs whose cotangent is zero on every lane drop out of the recursion (a loss on the
  // body acceleration alone touches one row of eight)
  int rows[PA], na = 0;
  for (int i = 0; i < p; ++i) {
    bool any = false;
    for (int l = 0; l < L; ++l) any |= g[i][l] != T(0) || gp[i][l] != T(0);
    if (any) rows[na++] = i;
  }
  for (int i = 0; i < n; ++i) lam[i] = zero;
  for (int i = 0; i < m * n; ++i) dk[i] = zero;
  std::vector<V> cring(cap * m, zero);
  const BlockKeys<T> gkeys(P, b0);
  std::vector<V> xbar(P.st ? P.scap * n : 0, zero);
  for (int64_t s = steps - 1; s >= 0; --s) {
    const V* x = &xs[s * n];
    const V* msk = &msks[s * m];
    actuate(&uds[s * m], umax, eff, m, u);
    load_w(P, q, s, b0, wk);
    for (int ii = 0; ii < na; ++ii) {
      const int i = rows[ii];
      V z = zero;
      for (int j = 0; j < n; ++j) z += c[i * n + j] * x[j];
      for (int a = 0; a < m; ++a) z += du[i * m + a] * u[a];
      for (int r = 0; r < q; ++r) z += dw[i * q + r] * wk[r];
      // d|z|/dz = sign(z) (0 at 0) at the step where the peak was reached
      const V sg = z > zero ? zero + T(1) : (z < zero ? zero - T(1) : zero);
      const M at_peak = kmax[i] == static_cast<typename Lanes<T>::I>(s);
      e[i] = T(2) * g[i] * z + (at_peak ? gp[i] * sg : zero);
    }
    for (int a = 0; a < m; ++a) gc[a] = zero;  // dL / d cmd_{s - d_s}
    for (int i = 0; i < n; ++i)
      for (int a = 0; a < m; ++a) gc[a] += gu[i * m + a] * lam[i];
    for (int ii = 0; ii < na; ++ii)
      for (int a = 0; a < m; ++a) gc[a] += du[rows[ii] * m + a] * e[rows[ii]];
    for (int a = 0; a < m; ++a) gc[a] = gc[a] * eff[a] * msk[a];
    if (P.d >= 0) {
      if (s >= P.d)
        for (int a = 0; a < m; ++a) cring[((s - P.d) % cap) * m + a] += gc[a];
    } else {
      int32_t ol[L];
      step_offsets(P, gkeys, s, b0, ol);
      for (int l = 0; l < L; ++l) {
        const int64_t j = s - ol[l];
        if (j < 0) continue;
        V* dst = &cring[(j % cap) * m];
        for (int a = 0; a < m; ++a) dst[a][l] += gc[a][l];
      }
    }
    if (P.st) {  // x_{s+1} read x_{s - e_s} through G_d
      V gx[NA];
      for (int i = 0; i < n; ++i) gx[i] = gd[i] * lam[0];
      for (int r = 1; r < n; ++r)
        for (int i = 0; i < n; ++i) gx[i] += gd[r * n + i] * lam[r];
      if (P.sd >= 0) {
        if (s >= P.sd)
          for (int i = 0; i < n; ++i) xbar[((s - P.sd) % P.scap) * n + i] += gx[i];
      } else {
        const int32_t* o = P.soff + s * P.soff_tstride;
        for (int l = 0; l < L; ++l) {
          const int64_t j = s - o[lane(P, b0, l)];
          if (j < 0) continue;
          V* dst = &xbar[(j % P.scap) * n];
          for (int i = 0; i < n; ++i) dst[i][l] += gx[i][l];
        }
      }
    }
    V cb[MA];
    V* own = &cring[(s % cap) * m];
    for (int a = 0; a < m; ++a) {
      cb[a] = own[a];
      own[a] = zero;
    }
    for (int a = 0; a < m; ++a)
      for (int j = 0; j < n; ++j) dk[a * n + j] += cb[a] * x[j];
    // lambda_s = Phi' lambda_{s+1} + C' e_s + K' cbar_s, the row loop outside so that the
    // n entries accumulate side by side (as matvec_rows does for the forward products)
    V nl[NA];
    for (int i = 0; i < n; ++i) nl[i] = phi[i] * lam[0];
    for (int r = 1; r < n; ++r)
      for (int i = 0; i < n; ++i) nl[i] += phi[r * n + i] * lam[r];
    for (int ii = 0; ii < na; ++ii)
      for (int i = 0; i < n; ++i) nl[i] += c[rows[ii] * n + i] * e[rows[ii]];
    for (int a = 0; a < m; ++a)
      for (int i = 0; i < n; ++i) nl[i] += k[a * n + i] * cb[a];
    if (P.st) {
      V* xo = &xbar[(s % P.scap) * n];
      for (int i = 0; i < n; ++i) {
        nl[i] += xo[i];
        xo[i] = zero;
      }
    }
    for (int i = 0; i < n; ++i) lam[i] = nl[i];
  }
  for (int i = 0; i < m * n; ++i) std::memcpy(P.dK + i * B + b0, &dk[i], sizeof(V));
}

// the project's plant sizes (n, m, q, p) get fully unrolled instantiations
template <typename T, int NT, int MT, int QT, int PT>
void block(const Problem<T>& P, int64_t b0) {
  if (P.dK) return adjoint_block<T, NT, MT, QT, PT>(P, b0);
  if (P.growth) return run_block<T, NT, MT, QT, PT, true>(P, b0);
  run_block<T, NT, MT, QT, PT, false>(P, b0);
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

// the CPUs this process may run on (its affinity mask where the OS has one): decided at run
// time, so a compiled program (and a sweep's checkpoint fingerprint) does not depend on it
inline int64_t usable_cpus() {
#if defined(__linux__)
  cpu_set_t cs;
  if (sched_getaffinity(0, sizeof cs, &cs) == 0) return std::max(1, CPU_COUNT(&cs));
#endif
  return std::max(1u, std::thread::hardware_concurrency());
}

template <typename T>
void run(const Problem<T>& P, int64_t n_threads) {
  constexpr int L = Lanes<T>::L;
  const int64_t blocks = P.B / L;
  if (n_threads <= 0) n_threads = usable_cpus();
  n_threads = std::max<int64_t>(1, std::min(n_threads, blocks));
  std::vector<std::thread> pool;
  for (int64_t t = 0; t < n_threads; ++t)
    pool.emplace_back([&P, t, n_threads, blocks] {
      for (int64_t b = t; b < blocks; b += n_threads) run_block_any(P, b * L);
    });
  for (auto& th : pool) th.join();
}

// An int32 offsets array, (Br,) or (T, Br), every entry in [0, cap) (checked on the Python
// side, enforced here): its data and time stride (0 or Br), or the reason it is refused.
inline const char* offsets(const ffi::AnyBuffer& a, int64_t steps, int64_t Br, int64_t cap,
                           const int32_t*& data, int64_t& tstride) {
  if (a.element_type() != ffi::DataType::S32) return "must be int32";
  const auto d = a.dimensions();
  if (d.size() == 1 && d[0] == Br) {
    tstride = 0;
  } else if (d.size() == 2 && d[0] == steps && d[1] == Br) {
    tstride = Br;
  } else {
    return "must be (n_real,) or (T, n_real)";
  }
  data = reinterpret_cast<const int32_t*>(a.untyped_data());
  const int64_t n = tstride ? steps * Br : Br;
  for (int64_t i = 0; i < n; ++i)
    if (data[i] < 0 || data[i] >= cap) return "an offset is outside [0, capacity)";
  return nullptr;
}

template <ffi::DataType DT>
ffi::Error Impl(ffi::Buffer<DT, 3> Phi, ffi::Buffer<DT, 3> Gu, ffi::Buffer<DT, 3> Gw,
                ffi::Buffer<DT, 3> C, ffi::Buffer<DT, 3> Du, ffi::Buffer<DT, 3> Dw,
                ffi::Buffer<DT, 3> K, ffi::AnyBuffer w, ffi::Buffer<DT, 2> bounds,
                ffi::Buffer<DT, 2> umax, ffi::Buffer<DT, 2> eff, ffi::Buffer<DT, 2> x0,
                ffi::AnyBuffer off, ffi::Buffer<DT, 2> g_ss, ffi::Buffer<DT, 2> g_pk,
                ffi::Buffer<DT, 3> Gd, ffi::AnyBuffer soff, int64_t n_real, int64_t delay_steps,
                int64_t capacity, int64_t st_delay_steps, int64_t st_capacity, double g_beta,
                double g_lo, double g_hi, double g_dt, int64_t g_every, double div_bound,
                int64_t n_threads, int64_t adjoint, int64_t growth, int64_t g_start, int64_t g_len, double probe_eps,
                ffi::ResultBuffer<DT, 2> sum_sq, ffi::ResultBuffer<DT, 2> peak,
                ffi::ResultBuffer<ffi::DataType::S32, 2> n_viol,
                ffi::ResultBuffer<ffi::DataType::S32, 1> diverged,
                ffi::ResultBuffer<ffi::DataType::S32, 1> diverged_at,
                ffi::ResultBuffer<DT, 2> win, ffi::ResultBuffer<DT, 3> dK) {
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
  P.cap = capacity;
  P.Br = n_real;
  if (P.B % kBatchMultiple != 0)
    return ffi::Error::InvalidArgument("batch must be a multiple of 16");
  if (n_real < 1 || n_real > P.B || P.B - n_real >= kBatchMultiple)
    return ffi::Error::InvalidArgument("n_real must be the batch before padding");
  if (delay_steps < -1 && delay_steps != -3)
    return ffi::Error::InvalidArgument("delay_steps must be >= -1, or -3 (generated)");
  if (capacity < 1 || (delay_steps >= 0 && capacity < delay_steps + 1))
    return ffi::Error::InvalidArgument("capacity must exceed the delay");
  if (P.n > NMAX || P.m > MMAX || P.q > QMAX || P.p > PMAX)
    return ffi::Error::InvalidArgument("sizes above n 16, m 4, q 4, p 16");
  if (w.element_type() != DT) return ffi::Error::InvalidArgument("w: dtype mismatch");
  if (wd.size() == 3 && wd[0] == P.Br && wd[2] == P.q) {
    P.w_per_sample = true;
    P.steps = wd[1];
  } else if (wd.size() == 2 && wd[1] == P.q) {
    P.w_per_sample = false;
    P.steps = wd[0];
  } else {
    return ffi::Error::InvalidArgument("w must be (T, q) or (n_real, T, q)");
  }
  if (delay_steps == -1) {
    const auto e = offsets(off, P.steps, P.Br, capacity, P.off, P.off_tstride);
    if (e) return ffi::Error::InvalidArgument(std::string("off: ") + e);
  } else if (delay_steps == -3) {
    const auto od = off.dimensions();
    if (off.element_type() != ffi::DataType::U32 || od.size() != 2 || od[0] != P.Br || od[1] != 4)
      return ffi::Error::InvalidArgument("off: generated delays take (n_real, 4) uint32 keys");
    if (!(g_dt > 0) || g_every < 1 || !(0 <= g_lo && g_lo <= g_hi) ||
        std::nearbyint(g_hi / g_dt) >= static_cast<double>(capacity))
      return ffi::Error::InvalidArgument("a generated delay does not fit [0, capacity)");
    P.gkeys = reinterpret_cast<const uint32_t*>(off.untyped_data());
    P.g_beta = g_beta;
    P.g_lo = g_lo;
    P.g_hi = g_hi;
    P.g_dt = g_dt;
    P.g_every = g_every;
  }
  P.st = st_delay_steps != -2;
  if (P.st) {
    P.sd = st_delay_steps;
    P.scap = st_capacity;
    auto gdd = Gd.dimensions();
    if (gdd[0] != P.n || gdd[1] != P.n || gdd[2] != P.B)
      return ffi::Error::InvalidArgument("Gd must be (n, n, B)");
    if (st_delay_steps < -1 || st_capacity < 1 ||
        (st_delay_steps >= 0 && st_capacity < st_delay_steps + 1))
      return ffi::Error::InvalidArgument("st_capacity must exceed the state delay");
    P.Gd = Gd.typed_data();
    if (st_delay_steps == -1) {
      const auto e = offsets(soff, P.steps, P.Br, st_capacity, P.soff, P.soff_tstride);
      if (e) return ffi::Error::InvalidArgument(std::string("soff: ") + e);
    }
  }
  P.growth = growth != 0;
  P.g_start = g_start;
  P.g_len = std::max<int64_t>(1, g_len);
  P.n_win = win->dimensions()[0];
  P.eps = static_cast<T>(probe_eps);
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
  P.umax = umax.typed_data();
  P.eff = eff.typed_data();
  P.x0 = x0.typed_data();
  P.sum_sq = sum_sq->typed_data();
  P.peak = peak->typed_data();
  P.win = win->typed_data();
  P.n_viol = n_viol->typed_data();
  P.diverged = diverged->typed_data();
  P.diverged_at = diverged_at->typed_data();
  P.g_ss = g_ss.typed_data();
  P.g_pk = g_pk.typed_data();
  std::fill(win->typed_data(), win->typed_data() + P.n_win * P.B, T(0));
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
      .Arg<ffi::Buffer<DT, 2>>()                          \
      .Arg<ffi::Buffer<DT, 2>>()                          \
      .Arg<ffi::AnyBuffer>()                              \
      .Arg<ffi::Buffer<DT, 2>>()                          \
      .Arg<ffi::Buffer<DT, 2>>()                          \
      .Arg<ffi::Buffer<DT, 3>>()                          \
      .Arg<ffi::AnyBuffer>()                              \
      .Attr<int64_t>("n_real")                            \
      .Attr<int64_t>("delay_steps")                       \
      .Attr<int64_t>("capacity")                          \
      .Attr<int64_t>("st_delay_steps")                    \
      .Attr<int64_t>("st_capacity")                       \
      .Attr<double>("g_beta")                             \
      .Attr<double>("g_lo")                               \
      .Attr<double>("g_hi")                               \
      .Attr<double>("g_dt")                               \
      .Attr<int64_t>("g_every")                           \
      .Attr<double>("div_bound")                          \
      .Attr<int64_t>("n_threads")                         \
      .Attr<int64_t>("adjoint")                           \
      .Attr<int64_t>("growth")                            \
      .Attr<int64_t>("g_start")                           \
      .Attr<int64_t>("g_len")                             \
      .Attr<double>("probe_eps")                          \
      .Ret<ffi::Buffer<DT, 2>>()                          \
      .Ret<ffi::Buffer<DT, 2>>()                          \
      .Ret<ffi::Buffer<ffi::DataType::S32, 2>>()          \
      .Ret<ffi::Buffer<ffi::DataType::S32, 1>>()          \
      .Ret<ffi::Buffer<ffi::DataType::S32, 1>>()          \
      .Ret<ffi::Buffer<DT, 2>>()                          \
      .Ret<ffi::Buffer<DT, 3>>()

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(LtiSimF32, Impl<ffi::DataType::F32>,
                              JAXSUSP_BIND(ffi::DataType::F32));
XLA_FFI_DEFINE_HANDLER_SYMBOL(LtiSimF64, Impl<ffi::DataType::F64>,
                              JAXSUSP_BIND(ffi::DataType::F64));

// the lane width this build chose, for the Python side's report (fastsim.lanes)
extern "C" int jaxsusp_vector_bytes() { return JAXSUSP_VBYTES; }
