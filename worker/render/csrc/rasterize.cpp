// Tile-based alpha compositing of 2D Gaussians on the CPU, forward and backward.
// Conventions follow gsplat 1.5: pixel centres at +0.5, alpha = min(0.999, o * exp(-sigma)),
// skip alpha < 1/255 or sigma < 0, stop before T drops to <= 1e-4, per-tile depth sort.
// Parallel over tiles (OpenMP); backward accumulates into per-thread buffers reduced in a fixed
// order, so gradients are race-free and deterministic for a given thread count.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <numeric>
#include <vector>
#include <omp.h>

namespace {

constexpr double ALPHA_MAX = 0.999;
constexpr double ALPHA_MIN = 1.0 / 255.0;
constexpr double T_MIN = 1e-4;

template <typename S>
inline void tile_range(const S* m, const int32_t* r, int tile, int tw, int th, int& x0, int& x1, int& y0, int& y1) {
  // same rounding as gsplat's isect_tiles: floor(mean/tile - radius/tile), ceil(mean/tile + radius/tile)
  const double mx = m[0] / tile, my = m[1] / tile, rx = double(r[0]) / tile, ry = double(r[1]) / tile;
  x0 = std::min(std::max(int(std::floor(mx - rx)), 0), tw);
  x1 = std::min(std::max(int(std::ceil(mx + rx)), 0), tw);
  y0 = std::min(std::max(int(std::floor(my - ry)), 0), th);
  y1 = std::min(std::max(int(std::ceil(my + ry)), 0), th);
}

template <typename S>
int64_t bin_impl(int64_t N, const S* means2d, const int32_t* radii, const S* depths, int W, int H, int tile,
                 int64_t* offsets, int32_t* ids, int64_t capacity) {
  const int tw = (W + tile - 1) / tile, th = (H + tile - 1) / tile, nt = tw * th;
  std::vector<int64_t> count(nt + 1, 0);
  for (int64_t g = 0; g < N; ++g) {
    if (radii[2 * g] <= 0 || radii[2 * g + 1] <= 0) continue;
    int x0, x1, y0, y1;
    tile_range(means2d + 2 * g, radii + 2 * g, tile, tw, th, x0, x1, y0, y1);
    for (int y = y0; y < y1; ++y)
      for (int x = x0; x < x1; ++x) count[y * tw + x + 1]++;
  }
  for (int t = 0; t < nt; ++t) count[t + 1] += count[t];
  const int64_t total = count[nt];
  if (ids == nullptr || capacity < total) return total;
  std::memcpy(offsets, count.data(), sizeof(int64_t) * (nt + 1));
  std::vector<int64_t> cur(count.begin(), count.end() - 1);
  for (int64_t g = 0; g < N; ++g) {
    if (radii[2 * g] <= 0 || radii[2 * g + 1] <= 0) continue;
    int x0, x1, y0, y1;
    tile_range(means2d + 2 * g, radii + 2 * g, tile, tw, th, x0, x1, y0, y1);
    for (int y = y0; y < y1; ++y)
      for (int x = x0; x < x1; ++x) ids[cur[y * tw + x]++] = int32_t(g);
  }
#pragma omp parallel for schedule(dynamic, 4)
  for (int t = 0; t < nt; ++t) {
    // ids within a tile are in increasing g order, so a stable sort breaks depth ties by index
    std::stable_sort(ids + offsets[t], ids + offsets[t + 1],
                     [&](int32_t a, int32_t b) { return depths[a] < depths[b]; });
  }
  return total;
}

// Per-tile copy of the tile's Gaussians into contiguous arrays, each with the pixel box (within
// the tile) where its alpha can reach 1/255: sigma <= log(255 o) bounds |dx| by
// sqrt(2 log(255 o) cov_xx). The loops run Gaussian-outer, pixel-inner over that box only, in
// depth order, with per-pixel transmittance, so the results equal the per-pixel loop of gsplat.
template <typename S>
struct TileCache {
  std::vector<S> x, y, a, b, c, o, lo, col;
  std::vector<int32_t> g;
  std::vector<int16_t> bx0, bx1, by0, by1;
  int n = 0;
  void load(int64_t beg, int64_t end, const int32_t* ids, const S* m, const S* cn, const S* op, const S* colors,
            int C, int X0, int Y0, int X1, int Y1) {
    const int64_t cnt = end - beg;
    for (auto* v : {&x, &y, &a, &b, &c, &o, &lo}) v->resize(cnt);
    for (auto* v : {&bx0, &bx1, &by0, &by1}) v->resize(cnt);
    g.resize(cnt);
    col.resize(cnt * C);
    n = 0;
    for (int64_t k = beg; k < end; ++k) {
      const int32_t id = ids[k];
      const S oo = op[id];
      if (!(oo >= S(ALPHA_MIN))) continue;  // can never reach alpha >= 1/255
      const S A = cn[3 * id], B = cn[3 * id + 1], Cc = cn[3 * id + 2];
      const S l = std::log(oo * S(255.0));
      const S det = A * Cc - B * B;
      if (!(det > 0)) continue;
      const S ex = std::sqrt(std::max(S(0), 2 * l * Cc / det)) + S(0.01);
      const S ey = std::sqrt(std::max(S(0), 2 * l * A / det)) + S(0.01);
      const S mx = m[2 * id], my = m[2 * id + 1];
      const int x0 = std::max(X0, int(std::ceil(mx - ex - S(0.5)))), x1 = std::min(X1 - 1, int(std::floor(mx + ex - S(0.5))));
      const int y0 = std::max(Y0, int(std::ceil(my - ey - S(0.5)))), y1 = std::min(Y1 - 1, int(std::floor(my + ey - S(0.5))));
      if (x0 > x1 || y0 > y1) continue;
      x[n] = mx; y[n] = my; a[n] = A; b[n] = B; c[n] = Cc; o[n] = oo; lo[n] = l; g[n] = id;
      bx0[n] = int16_t(x0 - X0); bx1[n] = int16_t(x1 - X0); by0[n] = int16_t(y0 - Y0); by1[n] = int16_t(y1 - Y0);
      std::memcpy(&col[size_t(n) * C], colors + int64_t(C) * id, sizeof(S) * C);
      ++n;
    }
  }
};

template <typename S>
void fwd_impl(int64_t N, int C, const S* means2d, const S* conics, const S* opac, const S* colors, int W, int H,
              int tile, const int64_t* offsets, const int32_t* ids, S* out_img, S* out_alpha, int64_t* last,
              S* out_median) {
  // out_median (may be null): per pixel, the C values of the Gaussian at which the transmittance
  // first drops to 0.5 or below (the median of the pixel's opacity along the ray), 0 where the
  // pixel never gets that opaque
  const int tw = (W + tile - 1) / tile, th = (H + tile - 1) / tile, nt = tw * th;
#pragma omp parallel
  {
    TileCache<S> tc;
    std::vector<S> T, acc;
    std::vector<int64_t> lastj, medj;
    std::vector<uint8_t> done;
#pragma omp for schedule(dynamic, 2)
    for (int t = 0; t < nt; ++t) {
      const int X0 = (t % tw) * tile, Y0 = (t / tw) * tile;
      const int X1 = std::min(W, X0 + tile), Y1 = std::min(H, Y0 + tile);
      const int tws = X1 - X0, np = tws * (Y1 - Y0);
      tc.load(offsets[t], offsets[t + 1], ids, means2d, conics, opac, colors, C, X0, Y0, X1, Y1);
      T.assign(np, S(1)); acc.assign(size_t(np) * C, S(0)); lastj.assign(np, -1); done.assign(np, 0);
      medj.assign(np, -1);
      int ndone = 0;
      for (int j = 0; j < tc.n && ndone < np; ++j) {
        const S gx = tc.x[j], gy = tc.y[j], A = tc.a[j], B = tc.b[j], Cc = tc.c[j], O = tc.o[j], L = tc.lo[j];
        const S* cc = &tc.col[size_t(j) * C];
        for (int ly = tc.by0[j]; ly <= tc.by1[j]; ++ly) {
          const S dy = gy - (S(Y0 + ly) + S(0.5));
          for (int lx = tc.bx0[j]; lx <= tc.bx1[j]; ++lx) {
            const int q = ly * tws + lx;
            if (done[q]) continue;
            const S dx = gx - (S(X0 + lx) + S(0.5));
            const S sigma = S(0.5) * (A * dx * dx + Cc * dy * dy) + B * dx * dy;
            if (sigma < 0 || sigma > L) continue;
            const S alpha = std::min(S(ALPHA_MAX), O * std::exp(-sigma));
            if (alpha < S(ALPHA_MIN)) continue;
            const S next_T = T[q] * (1 - alpha);
            if (next_T <= S(T_MIN)) { done[q] = 1; ++ndone; continue; }
            const S w = alpha * T[q];
            S* ac = &acc[size_t(q) * C];
            for (int ch = 0; ch < C; ++ch) ac[ch] += w * cc[ch];
            if (next_T <= S(0.5) && T[q] > S(0.5)) medj[q] = j;
            T[q] = next_T;
            lastj[q] = j;
          }
        }
      }
      for (int ly = 0; ly < Y1 - Y0; ++ly)
        for (int lx = 0; lx < tws; ++lx) {
          const int q = ly * tws + lx;
          const int64_t pix = int64_t(Y0 + ly) * W + X0 + lx;
          for (int ch = 0; ch < C; ++ch) out_img[pix * C + ch] = acc[size_t(q) * C + ch];
          out_alpha[pix] = 1 - T[q];
          last[pix] = lastj[q];  // index into the tile's filtered list
          if (out_median)
            for (int ch = 0; ch < C; ++ch) out_median[pix * C + ch] = medj[q] < 0 ? S(0) : tc.col[size_t(medj[q]) * C + ch];
        }
    }
  }
}

template <typename S>
void bwd_impl(int64_t N, int C, const S* means2d, const S* conics, const S* opac, const S* colors, int W, int H,
              int tile, const int64_t* offsets, const int32_t* ids, const S* out_alpha, const int64_t* last,
              const S* v_img, const S* v_alpha_out, S* v_means2d, S* v_conics, S* v_opac, S* v_colors) {
  const int tw = (W + tile - 1) / tile, th = (H + tile - 1) / tile, nt = tw * th;
  const int stride = 2 + 3 + 1 + C;
  const int nthr = omp_get_max_threads();
  std::vector<S> buf(size_t(nthr) * N * stride, S(0));
#pragma omp parallel
  {
    S* G = buf.data() + size_t(omp_get_thread_num()) * N * stride;
    TileCache<S> tc;
    std::vector<S> T, Tf, acc, vo, va, gsum(stride);
    std::vector<int64_t> lastj;
#pragma omp for schedule(static)
    for (int t = 0; t < nt; ++t) {
      const int X0 = (t % tw) * tile, Y0 = (t / tw) * tile;
      const int X1 = std::min(W, X0 + tile), Y1 = std::min(H, Y0 + tile);
      const int tws = X1 - X0, np = tws * (Y1 - Y0);
      tc.load(offsets[t], offsets[t + 1], ids, means2d, conics, opac, colors, C, X0, Y0, X1, Y1);
      T.resize(np); Tf.resize(np); lastj.resize(np); va.resize(np);
      acc.assign(size_t(np) * C, S(0)); vo.resize(size_t(np) * C);
      int64_t maxlast = -1;
      for (int ly = 0; ly < Y1 - Y0; ++ly)
        for (int lx = 0; lx < tws; ++lx) {
          const int q = ly * tws + lx;
          const int64_t pix = int64_t(Y0 + ly) * W + X0 + lx;
          Tf[q] = T[q] = 1 - out_alpha[pix];
          lastj[q] = last[pix];
          maxlast = std::max(maxlast, lastj[q]);
          va[q] = v_alpha_out ? v_alpha_out[pix] : S(0);
          for (int ch = 0; ch < C; ++ch) vo[size_t(q) * C + ch] = v_img[pix * C + ch];
        }
      for (int64_t j = maxlast; j >= 0; --j) {
        const S gx = tc.x[j], gy = tc.y[j], A = tc.a[j], B = tc.b[j], Cc = tc.c[j], O = tc.o[j], L = tc.lo[j];
        const S* cc = &tc.col[size_t(j) * C];
        std::fill(gsum.begin(), gsum.end(), S(0));
        bool any = false;
        for (int ly = tc.by0[j]; ly <= tc.by1[j]; ++ly) {
          const S dy = gy - (S(Y0 + ly) + S(0.5));
          for (int lx = tc.bx0[j]; lx <= tc.bx1[j]; ++lx) {
            const int q = ly * tws + lx;
            if (j > lastj[q]) continue;
            const S dx = gx - (S(X0 + lx) + S(0.5));
            const S sigma = S(0.5) * (A * dx * dx + Cc * dy * dy) + B * dx * dy;
            if (sigma < 0 || sigma > L) continue;
            const S vis = std::exp(-sigma);
            const S raw = O * vis;
            const S alpha = std::min(S(ALPHA_MAX), raw);
            if (alpha < S(ALPHA_MIN)) continue;
            any = true;
            const S ra = 1 / (1 - alpha);
            T[q] *= ra;
            const S fac = alpha * T[q];
            S* ac = &acc[size_t(q) * C];
            const S* v = &vo[size_t(q) * C];
            S v_a = 0;
            for (int ch = 0; ch < C; ++ch) {
              gsum[6 + ch] += fac * v[ch];
              v_a += (cc[ch] * T[q] - ac[ch] * ra) * v[ch];
              ac[ch] += cc[ch] * fac;
            }
            v_a += Tf[q] * ra * va[q];
            if (raw <= S(ALPHA_MAX)) {
              const S v_sigma = -raw * v_a;
              gsum[2] += S(0.5) * v_sigma * dx * dx;
              gsum[3] += v_sigma * dx * dy;
              gsum[4] += S(0.5) * v_sigma * dy * dy;
              gsum[0] += v_sigma * (A * dx + B * dy);
              gsum[1] += v_sigma * (B * dx + Cc * dy);
              gsum[5] += vis * v_a;
            }
          }
        }
        if (any) {
          S* dst = G + size_t(tc.g[j]) * stride;
          for (int q = 0; q < stride; ++q) dst[q] += gsum[q];
        }
      }
    }
#pragma omp for schedule(static)
    for (int64_t g = 0; g < N; ++g) {
      S* dst = buf.data() + size_t(g) * stride;  // thread 0's slot receives the sum
      for (int th_i = 1; th_i < nthr; ++th_i) {
        const S* src = buf.data() + (size_t(th_i) * N + g) * stride;
        for (int j = 0; j < stride; ++j) dst[j] += src[j];
      }
      v_means2d[2 * g] = dst[0]; v_means2d[2 * g + 1] = dst[1];
      v_conics[3 * g] = dst[2]; v_conics[3 * g + 1] = dst[3]; v_conics[3 * g + 2] = dst[4];
      v_opac[g] = dst[5];
      for (int ch = 0; ch < C; ++ch) v_colors[int64_t(C) * g + ch] = dst[6 + ch];
    }
  }
}

}  // namespace

extern "C" {
#define EXPORT(S, suf)                                                                                        \
  int64_t giga_bin_##suf(int64_t N, const S* m, const int32_t* r, const S* d, int W, int H, int tile,          \
                         int64_t* off, int32_t* ids, int64_t cap, int nthreads) {                              \
    omp_set_num_threads(nthreads);                                                                             \
    return bin_impl<S>(N, m, r, d, W, H, tile, off, ids, cap);                                                 \
  }                                                                                                            \
  void giga_fwd_##suf(int64_t N, int C, const S* m, const S* cn, const S* o, const S* col, int W, int H,       \
                      int tile, const int64_t* off, const int32_t* ids, S* img, S* alpha, int64_t* last,       \
                      S* median, int nthreads) {                                                               \
    omp_set_num_threads(nthreads);                                                                             \
    fwd_impl<S>(N, C, m, cn, o, col, W, H, tile, off, ids, img, alpha, last, median);                          \
  }                                                                                                            \
  void giga_bwd_##suf(int64_t N, int C, const S* m, const S* cn, const S* o, const S* col, int W, int H,       \
                      int tile, const int64_t* off, const int32_t* ids, const S* alpha, const int64_t* last,   \
                      const S* v_img, const S* v_alpha, S* vm, S* vcn, S* vo, S* vcol, int nthreads) {         \
    omp_set_num_threads(nthreads);                                                                             \
    bwd_impl<S>(N, C, m, cn, o, col, W, H, tile, off, ids, alpha, last, v_img, v_alpha, vm, vcn, vo, vcol);    \
  }
EXPORT(float, f32)
EXPORT(double, f64)
}
