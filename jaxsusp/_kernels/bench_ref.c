/* The C reference of `jaxsusp bench` (jaxsusp/experiments/bench.py): the plain loop a C
 * programmer would write for the user workload, so the benchmark's ratios are measured
 * against it on the machine it runs on, not quoted.
 *
 * Per sample (batch-last arrays, the sample index fastest) and step k:
 *   cmd_k = K x_k;  u_k = eff * clip(cmd_{k - off[k]}, -u_max, u_max) (0 before t = 0)
 *   z_k = C x_k + D_u u_k + D_w w_k: sum of squares, peak and bound violations while alive;
 *   x_{k+1} = Phi x_k + G_u u_k + G_w w_k (+ G_d x_{k - soff[k]}, the history before t = 0
 *   being x0); |x_i| > div_bound or NaN: diverged, frozen.
 * Blocks of 16 samples with the lane loop innermost (GCC vectorises it for the machine's
 * vector width), OpenMP over blocks. Built by the benchmark with -O3 -march=native -fopenmp.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define L 16
#define NMAX 16
#define MMAX 4
#define QMAX 4
#define PMAX 16

static void block(int64_t n, int64_t m, int64_t q, int64_t p, int64_t B, int64_t T, int64_t cap,
                  const float *Phi, const float *Gu, const float *Gw, const float *C,
                  const float *Du, const float *Dw, const float *K, const float *w,
                  const int32_t *off, const float *eff, float u_max, float div_bound,
                  const float *bounds, const float *Gd, const int32_t *soff, int64_t scap,
                  const float *x0, float *sum_sq, float *peak, int32_t *n_viol,
                  int32_t *diverged, int64_t b0) {
  float x[NMAX][L], xn[NMAX][L], u[MMAX][L], ss[PMAX][L], pk[PMAX][L], nv[PMAX][L];
  int32_t dead[L];
  float *ring = calloc((size_t)(cap * m * L), sizeof(float));
  float *xring = Gd ? malloc((size_t)(scap * n * L) * sizeof(float)) : NULL;
#define AT(M, i, l) (M)[(i) * B + b0 + (l)]
  for (int64_t i = 0; i < n; ++i)
    for (int l = 0; l < L; ++l) x[i][l] = AT(x0, i, l);
  for (int64_t j = 0; Gd && j < scap; ++j)
    for (int64_t i = 0; i < n; ++i)
      for (int l = 0; l < L; ++l) xring[(j * n + i) * L + l] = x[i][l];
  memset(ss, 0, sizeof ss);
  memset(pk, 0, sizeof pk);
  memset(nv, 0, sizeof nv);
  memset(dead, 0, sizeof dead);
  for (int64_t s = 0; s < T; ++s) {
    float *slot = ring + (s % cap) * m * L;
    for (int64_t a = 0; a < m; ++a) {
      float acc[L] = {0};
      for (int64_t j = 0; j < n; ++j)
        for (int l = 0; l < L; ++l) acc[l] += AT(K, a * n + j, l) * x[j][l];
      for (int l = 0; l < L; ++l) slot[a * L + l] = acc[l];
    }
    for (int l = 0; l < L; ++l) {
      const int64_t j = s - off[s * B + b0 + l];
      for (int64_t a = 0; a < m; ++a) {
        float v = j < 0 ? 0.0f : ring[((j % cap) * m + a) * L + l];
        u[a][l] = AT(eff, a, l) * (v < -u_max ? -u_max : (v > u_max ? u_max : v));
      }
    }
    const float *wk = w + s * q * B + b0;
    for (int64_t i = 0; i < p; ++i) {
      float z[L] = {0};
      for (int64_t j = 0; j < n; ++j)
        for (int l = 0; l < L; ++l) z[l] += AT(C, i * n + j, l) * x[j][l];
      for (int64_t a = 0; a < m; ++a)
        for (int l = 0; l < L; ++l) z[l] += AT(Du, i * m + a, l) * u[a][l];
      for (int64_t r = 0; r < q; ++r)
        for (int l = 0; l < L; ++l) z[l] += AT(Dw, i * q + r, l) * wk[r * B + l];
      for (int l = 0; l < L; ++l) {
        const float zc = dead[l] ? 0.0f : z[l], az = fabsf(zc);
        ss[i][l] += zc * zc;
        pk[i][l] = az > pk[i][l] ? az : pk[i][l];
        nv[i][l] += az > AT(bounds, i, l) ? 1.0f : 0.0f;
      }
    }
    float xd[NMAX][L];
    if (Gd) {
      float *slot_x = xring + (s % scap) * n * L;
      for (int64_t i = 0; i < n; ++i)
        for (int l = 0; l < L; ++l) slot_x[i * L + l] = x[i][l];
      for (int l = 0; l < L; ++l) {
        const int64_t j = ((s - soff[s * B + b0 + l]) % scap + scap) % scap;
        for (int64_t i = 0; i < n; ++i) xd[i][l] = xring[(j * n + i) * L + l];
      }
    }
    int32_t ok[L];
    for (int l = 0; l < L; ++l) ok[l] = 1;
    for (int64_t i = 0; i < n; ++i) {
      float acc[L] = {0};
      for (int64_t j = 0; j < n; ++j)
        for (int l = 0; l < L; ++l) acc[l] += AT(Phi, i * n + j, l) * x[j][l];
      for (int64_t a = 0; a < m; ++a)
        for (int l = 0; l < L; ++l) acc[l] += AT(Gu, i * m + a, l) * u[a][l];
      for (int64_t r = 0; r < q; ++r)
        for (int l = 0; l < L; ++l) acc[l] += AT(Gw, i * q + r, l) * wk[r * B + l];
      for (int64_t j = 0; Gd && j < n; ++j)
        for (int l = 0; l < L; ++l) acc[l] += AT(Gd, i * n + j, l) * xd[j][l];
      for (int l = 0; l < L; ++l) {
        xn[i][l] = acc[l];
        ok[l] &= fabsf(acc[l]) <= div_bound;
      }
    }
    for (int l = 0; l < L; ++l) dead[l] |= !ok[l];
    for (int64_t i = 0; i < n; ++i)
      for (int l = 0; l < L; ++l) x[i][l] = dead[l] ? x[i][l] : xn[i][l];
  }
  for (int64_t i = 0; i < p; ++i)
    for (int l = 0; l < L; ++l) {
      AT(sum_sq, i, l) = ss[i][l];
      AT(peak, i, l) = pk[i][l];
      AT(n_viol, i, l) = (int32_t)nv[i][l];
    }
  for (int l = 0; l < L; ++l) diverged[b0 + l] = dead[l];
#undef AT
  free(ring);
  free(xring);
}

/* Shapes (B a multiple of 16): Phi (n, n, B), Gu (n, m, B), Gw (n, q, B), C (p, n, B),
 * Du (p, m, B), Dw (p, q, B), K (m, n, B), w (T, q, B), off (T, B) int32 in [0, cap),
 * eff (m, B), bounds (p, B), x0 (n, B); a state delay: Gd (n, n, B) and soff (T, B) int32 in
 * [0, scap) (Gd NULL: none); outputs sum_sq, peak, n_viol (p, B), diverged (B,). Returns 0,
 * or -1 for sizes above n 16, m 4, q 4, p 16. */
int jaxsusp_bench_ref_f32(int64_t n, int64_t m, int64_t q, int64_t p, int64_t B, int64_t T,
                          int64_t cap, const float *Phi, const float *Gu, const float *Gw,
                          const float *C, const float *Du, const float *Dw, const float *K,
                          const float *w, const int32_t *off, const float *eff, float u_max,
                          float div_bound, const float *bounds, const float *Gd,
                          const int32_t *soff, int64_t scap, const float *x0, float *sum_sq,
                          float *peak, int32_t *n_viol, int32_t *diverged) {
  if (n > NMAX || m > MMAX || q > QMAX || p > PMAX || B % L) return -1;
#pragma omp parallel for schedule(static)
  for (int64_t b0 = 0; b0 < B; b0 += L)
    block(n, m, q, p, B, T, cap, Phi, Gu, Gw, C, Du, Dw, K, w, off, eff, u_max, div_bound,
          bounds, Gd, soff, scap, x0, sum_sq, peak, n_viol, diverged, b0);
  return 0;
}
