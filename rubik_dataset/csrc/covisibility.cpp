// Native CPU kernel of rubik_dataset.covisibility (SPEC §2–3): co-visibility labels and
// the exact median scale ratio and viewpoint angle of a range of pairs. Built on first
// use by rubik_dataset/native.py (c++ -O3 -march=native) and called through ctypes,
// which releases the GIL, so Python threads run chunks of a batch in parallel.
//
// The math is that of covisibility._direction_kernel (see its module docstring for the
// algebra), in the input's precision like the torch path. What makes it fast:
// - per row, one branch-free loop over all pixels that the compiler vectorises (the
//   four bilinear taps become gathers), then a scalar pass over the co-visible pixels;
// - no square root or atan2 per pixel: medians only need an order, so each co-visible
//   pixel keeps a monotone key of its criterion,
//     scale ratio r:     r² = max(d1², d2²) / min(d1², d2²)
//     viewpoint angle θ: k = sin²θ for θ <= 90°, 2 − sin²θ beyond,
//   with sin²θ = |X2 × t|² / (|X2 × t|² + (X2 · (X2 − t))²), accurate for small angles;
// - exact medians without sorting: a per-pair histogram over the float32 bit pattern
//   of the key (monotone for non-negative floats) gives the bin(s) of the middle
//   rank(s); only the values in those bins are selected exactly (nth_element). The two
//   middle keys are mapped back to r and θ.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>

namespace {

constexpr uint8_t OUTSIDE = 0, OCCLUDED = 1, COVISIBLE = 2, INVALID = 3;
constexpr double BORDER_TOL_PX = 1e-3;  // = covisibility.BORDER_TOL_PX

// r² in [1, 2^12) with 512 bins per octave; larger values share the last bin.
constexpr int SHIFT_R = 14, NB_R = 12 << (23 - SHIFT_R);
constexpr uint32_t ONE_BITS = 0x3F800000u;  // 1.0f
// k in [2^-40, 2): 256 bins per octave; smaller keys (θ < 1e-4°) share the first bin.
constexpr int SHIFT_A = 15, NB_A = 41 << (23 - SHIFT_A);
constexpr uint32_t MIN_A_BITS = 87u << 23;  // 2^-40 as float32

inline int clamp_bin(int64_t b, int nb) { return b < 0 ? 0 : (b >= nb ? nb - 1 : static_cast<int>(b)); }

inline uint32_t float_bits(double x) {
  const float f = static_cast<float>(x);  // rounding is monotone, so bins stay ordered
  uint32_t u;
  std::memcpy(&u, &f, sizeof u);
  return u;
}

inline int bin_ratio(double r2) {
  return clamp_bin(static_cast<int64_t>(float_bits(r2) >> SHIFT_R) - (ONE_BITS >> SHIFT_R), NB_R);
}

inline int bin_angle(double k) {
  return clamp_bin(static_cast<int64_t>(float_bits(k) >> SHIFT_A) - (MIN_A_BITS >> SHIFT_A), NB_A);
}

// Pull a map into cache with a sequential pass (one load per cache line): the
// hardware prefetcher streams it, whereas the taps would miss on scattered lines.
template <typename T>
void warm(const T* x, int64_t n) {
  T acc = 0;
  for (int64_t i = 0; i < n; i += 64 / sizeof(T)) acc += x[i];
  asm volatile("" : : "r"(&acc) : "memory");
}

// Histograms are kept in NCOPY interleaved copies (pixel u counts in copy u % NCOPY):
// neighbouring pixels mostly fall into the same bin, and a single copy would chain
// every increment on the previous one through memory.
constexpr int NCOPY = 4;

// One direction src -> dst. p: the 21 per-pair constants of covisibility._direction_params.
// Appends the keys of the co-visible pixels to rk / ak and counts them in hr / ha.
// Each row runs in two loops: a branch-free one over all pixels that the compiler
// vectorises (the four bilinear taps become gathers), then a scalar one that appends
// the co-visible pixels' keys and counts them in the histograms. T is the input and
// compute type (as the torch path: float32 in, float32 math); the angle key is formed
// in double, since folded sin²θ needs more than float's resolution near 90°.
template <typename T, bool NORMALS>
int64_t direction(const T* __restrict ds, const T* __restrict dd, const T* __restrict ns, const double* pd,
                  int64_t Hs, int64_t Ws, int64_t Hd, int64_t Wd, double tau_, double sin_eps_,
                  uint8_t* __restrict lab, double* __restrict rk, double* __restrict ak, int64_t n,
                  int32_t* __restrict hr, int32_t* __restrict ha, double* __restrict rrow,
                  double* __restrict krow) {
  T p[21];
  for (int i = 0; i < 21; ++i) p[i] = static_cast<T>(pd[i]);
  const T a0 = p[0], a1 = p[1], a2 = p[2], a3 = p[3], a4 = p[4], a5 = p[5], a6 = p[6], a7 = p[7], a8 = p[8];
  const T tx = p[9], ty = p[10], tz = p[11];
  const T fx = p[12], sk = p[13], cx = p[14], fy = p[15], cy = p[16], c = p[17];
  const T r20 = p[18], r21 = p[19], r22 = p[20];
  const T tau = static_cast<T>(tau_), sin_eps = static_cast<T>(sin_eps_);
  const T e = static_cast<T>(BORDER_TOL_PX), umax = static_cast<T>(Wd - 1), vmax = static_cast<T>(Hd - 1);
  const T inf = std::numeric_limits<T>::infinity();
  const int32_t iu_max = static_cast<int32_t>(Wd - 2), iv_max = static_cast<int32_t>(Hd - 2), wd = static_cast<int32_t>(Wd);
  warm(dd, Hd * Wd);
  for (int64_t v = 0; v < Hs; ++v) {
    const T dv = static_cast<T>(v);
    const T bx = a1 * dv + a2, by = a4 * dv + a5, bz = a7 * dv + a8;
    const T* drow = ds + v * Ws;
    const T* nrow = NORMALS ? ns + 3 * v * Ws : nullptr;
    uint8_t* lrow = lab + v * Ws;
    for (int64_t u = 0; u < Ws; ++u) {
      const T d0 = drow[u];
      const bool valid = (d0 > 0) & (d0 < inf);  // false for NaN
      const T d = valid ? d0 : T(1);              // keeps the arithmetic finite
      const T du = static_cast<T>(u);
      const T x = d * (a0 * du + bx) + tx, y = d * (a3 * du + by) + ty, z = d * (a6 * du + bz) + tz;
      const T iz = T(1) / z;
      const T u2 = (fx * x + sk * y) * iz + cx, v2 = fy * y * iz + cy;
      const bool inside = valid & (z > 0) & (u2 >= -e) & (u2 <= umax + e) & (v2 >= -e) & (v2 <= vmax + e);
      // bilinear taps, clamped so that a sample on the last row / column stays inside
      T uc = inside ? u2 : T(0), vc = inside ? v2 : T(0);
      uc = uc < 0 ? T(0) : (uc > umax ? umax : uc);
      vc = vc < 0 ? T(0) : (vc > vmax ? vmax : vc);
      int32_t iu = static_cast<int32_t>(uc), iv = static_cast<int32_t>(vc);
      iu = iu > iu_max ? iu_max : iu;
      iv = iv > iv_max ? iv_max : iv;
      const T fu = uc - static_cast<T>(iu), fv = vc - static_cast<T>(iv);
      const int32_t o = iv * wd + iu;
      const T g00 = dd[o], g01 = dd[o + 1], g10 = dd[o + wd], g11 = dd[o + wd + 1];
      const bool taps = (g00 > 0) & (g00 < inf) & (g01 > 0) & (g01 < inf) & (g10 > 0) & (g10 < inf) &
                        (g11 > 0) & (g11 < inf);
      const T d2s = (1 - fv) * ((1 - fu) * g00 + fu * g01) + fv * ((1 - fu) * g10 + fu * g11);
      const T d_hat = d2s * (d + c) * iz - c;
      bool covis = inside & taps & (std::fabs(d_hat - d) <= tau * d);
      if (NORMALS) {
        const T rn = r20 * nrow[3 * u] + r21 * nrow[3 * u + 1] + r22 * nrow[3 * u + 2];
        covis = covis & !(rn > sin_eps);  // a NaN normal does not fail the test
      }
      lrow[u] = !valid ? INVALID : (!inside ? OUTSIDE : (covis ? COVISIBLE : OCCLUDED));
      // distances to the two centres: |X1| = |X2 - t|, |X1 - c2| = |X2|
      const T ex = x - tx, ey = y - ty, ez = z - tz;
      const T q2 = x * x + y * y + z * z, q1 = ex * ex + ey * ey + ez * ez;
      rrow[u] = q1 > q2 ? q1 / q2 : q2 / q1;
      const T crx = y * tz - z * ty, cry = z * tx - x * tz, crz = x * ty - y * tx;
      const double cr2 = crx * crx + cry * cry + crz * crz, dot = x * ex + y * ey + z * ez;
      const double s = cr2 / (cr2 + dot * dot);
      krow[u] = dot >= 0 ? s : 2 - s;
    }
    for (int64_t u = 0; u < Ws; ++u) {
      if (lrow[u] != COVISIBLE) continue;
      const int copy = static_cast<int>(u % NCOPY);
      rk[n] = rrow[u];
      ak[n] = krow[u];
      ++hr[copy * NB_R + bin_ratio(rrow[u])];
      ++ha[copy * NB_A + bin_angle(krow[u])];
      ++n;
    }
  }
  return n;
}

template <typename T>
int64_t direction(const T* ds, const T* dd, const T* ns, const double* p, int64_t Hs, int64_t Ws, int64_t Hd,
                  int64_t Wd, double tau, double sin_eps, uint8_t* lab, double* rk, double* ak, int64_t n,
                  int32_t* hr, int32_t* ha, double* rowbuf) {
  if (ns != nullptr)
    return direction<T, true>(ds, dd, ns, p, Hs, Ws, Hd, Wd, tau, sin_eps, lab, rk, ak, n, hr, ha, rowbuf,
                              rowbuf + Ws);
  return direction<T, false>(ds, dd, ns, p, Hs, Ws, Hd, Wd, tau, sin_eps, lab, rk, ak, n, hr, ha, rowbuf,
                             rowbuf + Ws);
}

// Sum the NCOPY copies of a histogram into the first one.
void fold_copies(int32_t* h, int nb) {
  for (int k = 1; k < NCOPY; ++k)
    for (int b = 0; b < nb; ++b) h[b] += h[k * nb + b];
}

// The two middle order statistics (ranks (n-1)/2 and n/2) of vals[0:n] given their
// histogram (bin b = float32 bits >> SHIFT minus BASE, clamped to [0, nb)); buf has room
// for n values. Candidates are picked by comparing float32 values with the bounds of the
// middle bins, which selects exactly the values the histogram counted there, branch-free.
template <int SHIFT, uint32_t BASE>
void middle_pair(const double* vals, int64_t n, const int32_t* hist, int nb, double* buf, double* lo,
                 double* hi) {
  const int64_t k_lo = (n - 1) / 2, k_hi = n / 2;
  int64_t cum = 0, before = 0;
  int b_lo = -1, b_hi = nb - 1;
  for (int b = 0; b < nb; ++b) {
    const int64_t next = cum + hist[b];
    if (b_lo < 0 && next > k_lo) { b_lo = b; before = cum; }
    if (next > k_hi) { b_hi = b; break; }
    cum = next;
  }
  const float inf = std::numeric_limits<float>::infinity();
  auto bin_start = [](int b) {
    const uint32_t bits = static_cast<uint32_t>(b + (BASE >> SHIFT)) << SHIFT;
    float f;
    std::memcpy(&f, &bits, sizeof f);
    return f;
  };
  const float f_lo = b_lo == 0 ? -inf : bin_start(b_lo);  // the end bins also hold the clamped values
  const float f_hi = b_hi == nb - 1 ? inf : bin_start(b_hi + 1);
  int64_t m = 0;
  for (int64_t i = 0; i < n; ++i) {
    const double v = vals[i];
    const float f = static_cast<float>(v);
    buf[m] = v;
    m += (f >= f_lo) & (f < f_hi);
  }
  const int64_t j = k_lo - before;
  std::nth_element(buf, buf + j, buf + m);
  *lo = buf[j];
  *hi = k_hi == k_lo ? *lo : *std::min_element(buf + j + 1, buf + m);
}

double angle_deg(double k) {  // inverse of the angle key
  const double rad = k <= 1 ? std::asin(std::sqrt(k)) : M_PI - std::asin(std::sqrt(2 - k));
  return rad * (180.0 / M_PI);
}

// Scratch memory kept per thread between calls: fresh pages for every call would cost
// more page faults than the pixels of a small batch.
template <typename T>
struct Scratch {
  T* data = nullptr;
  size_t size = 0;
  ~Scratch() { std::free(data); }
};

template <typename T, int SLOT>
T* thread_scratch(size_t n) {
  thread_local Scratch<T> s;
  if (s.size < n) {
    std::free(s.data);
    s.data = static_cast<T*>(std::malloc(n * sizeof(T)));
    s.size = s.data ? n : 0;
  }
  return s.data;
}

template <typename T>
int pair_criteria(const T* d1, const T* d2, const T* n1, const T* n2, const double* P12, const double* P21,
                  int64_t b0, int64_t b1, int64_t H1, int64_t W1, int64_t H2, int64_t W2, double tau,
                  double sin_eps, uint8_t* lab1, uint8_t* lab2, int64_t* count, double* scale,
                  double* angle) {
  const int64_t N1 = H1 * W1, N2 = H2 * W2, N = N1 + N2;
  double* rk = thread_scratch<double, 0>(3 * N + 2 * std::max(W1, W2));
  int32_t* hist = thread_scratch<int32_t, 1>(NCOPY * (NB_R + NB_A));
  if (rk == nullptr || hist == nullptr) return -1;
  double* ak = rk + N;
  double* buf = ak + N;
  double* rowbuf = buf + N;
  int32_t *hr = hist, *ha = hist + NCOPY * NB_R;
  for (int64_t b = b0; b < b1; ++b) {
    std::memset(hist, 0, NCOPY * (NB_R + NB_A) * sizeof(int32_t));
    int64_t n = direction<T>(d1 + b * N1, d2 + b * N2, n1 ? n1 + 3 * b * N1 : nullptr, P12 + 21 * b, H1, W1, H2,
                             W2, tau, sin_eps, lab1 + b * N1, rk, ak, 0, hr, ha, rowbuf);
    n = direction<T>(d2 + b * N2, d1 + b * N1, n2 ? n2 + 3 * b * N2 : nullptr, P21 + 21 * b, H2, W2, H1, W1,
                     tau, sin_eps, lab2 + b * N2, rk, ak, n, hr, ha, rowbuf);
    count[b] = n;
    fold_copies(hr, NB_R);
    fold_copies(ha, NB_A);
    if (n == 0) {
      scale[b] = angle[b] = NAN;
      continue;
    }
    double lo, hi;
    middle_pair<SHIFT_R, ONE_BITS>(rk, n, hr, NB_R, buf, &lo, &hi);
    scale[b] = (std::sqrt(lo) + std::sqrt(hi)) / 2;
    middle_pair<SHIFT_A, MIN_A_BITS>(ak, n, ha, NB_A, buf, &lo, &hi);
    angle[b] = (angle_deg(lo) + angle_deg(hi)) / 2;
  }
  return 0;
}

}  // namespace

// ABI: depth maps (B, H, W) and normals (B, H, W, 3) C-contiguous (normals may be NULL),
// per-pair constants (B, 21) float64 for each direction; pairs [b0, b1) are processed and
// written into lab1 (B, H1, W1), lab2 (B, H2, W2) uint8 and count / scale / angle (B,).
// Returns 0, or -1 when scratch memory could not be allocated.
#define RUBIK_EXPORT(NAME, T)                                                                          \
  extern "C" int NAME(const T* d1, const T* d2, const T* n1, const T* n2, const double* P12,           \
                      const double* P21, int64_t b0, int64_t b1, int64_t H1, int64_t W1, int64_t H2,    \
                      int64_t W2, double tau, double sin_eps, uint8_t* lab1, uint8_t* lab2,             \
                      int64_t* count, double* scale, double* angle) {                                   \
    return pair_criteria<T>(d1, d2, n1, n2, P12, P21, b0, b1, H1, W1, H2, W2, tau, sin_eps, lab1, lab2, \
                            count, scale, angle);                                                       \
  }
RUBIK_EXPORT(rubik_pair_criteria_f32, float)
RUBIK_EXPORT(rubik_pair_criteria_f64, double)

extern "C" int rubik_native_abi_version() { return 1; }
