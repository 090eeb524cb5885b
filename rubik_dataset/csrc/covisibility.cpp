// Native CPU kernel of rubik_dataset.covisibility (SPEC §2–3): co-visibility labels and
// the exact median scale ratio and viewpoint angle of a range of pairs. Built on first
// use by rubik_dataset/native.py (c++ -O3 -march=native) and called through ctypes,
// which releases the GIL, so Python threads run chunks of a batch in parallel.
//
// The math is that of covisibility._direction_kernel (see its module docstring for the
// algebra), in the input's precision like the torch path. Two implementations:
// - portable C++ (any compiler / CPU; float64 input always uses it): per row, one
//   branch-free loop that the compiler vectorises, then a scalar pass over the
//   co-visible pixels;
// - float32 SIMD kernels with intrinsics, AVX2 (8 pixels per step) and AVX-512 (16),
//   compiled when -march=native offers them: see "float32 on AVX2" below. They give the
//   same labels; their keys are float32-exact (see there).
// Common to both: no square root or atan2 per pixel, since medians only need an order:
// each co-visible pixel keeps a monotone key of its criterion, r² for the scale ratio
// and a monotone function of the viewpoint angle θ; and exact medians without sorting:
// a per-pair histogram over the float32 bit pattern of the key (monotone in its value)
// gives the bin(s) of the middle rank(s); only the keys in those bins are selected
// exactly (nth_element), and the two middle keys are mapped back to r and θ.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <utility>
// SIMD kernels for float32, chosen at compile time by what -march=native offers
// (rubik_dataset.native retries with -DRUBIK_NO_SIMD should a compiler fail on them)
#if !defined(RUBIK_NO_SIMD) && defined(__AVX2__) && defined(__FMA__) && defined(__BMI2__) && defined(__POPCNT__)
#include <immintrin.h>
#define RUBIK_AVX2 1
#else
#define RUBIK_AVX2 0
#endif
#if RUBIK_AVX2 && defined(__AVX512F__) && defined(__AVX512BW__) && defined(__AVX512VL__) && defined(__AVX512DQ__)
#define RUBIK_AVX512 1
#else
#define RUBIK_AVX512 0
#endif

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

#if RUBIK_AVX2
// ======================================================================================
// float32 on AVX2 + FMA + BMI2 (x86-64 since 2013): the tests of `direction`, 8 pixels
// at a time, written with intrinsics because the compiler's version of that loop is bound
// by its gathers and mask spills. What differs:
// - bilinear taps: per pixel two 8-byte loads ((o, o+1) and (o+W, o+W+1)) and a 4×4
//   transpose per 8 pixels, instead of four 8-lane gathers (several times slower here);
//   an invalid tap needs one test only (min of the taps > 0): NaN and inf taps make the
//   sample NaN or inf, which fails the depth test;
// - each row runs in two stages, projection then sampling and tests, which keeps each
//   loop's dependency chain short enough for the out-of-order core to overlap blocks;
// - a block whose pixels all fall outside the destination (or have no depth) skips the
//   sampling, and a block without co-visible pixels skips the keys;
// - keys are formed in registers and the co-visible lanes packed to the front with one
//   permute (AVX-512: compress); the next row's depth and normals are prefetched;
// - keys are uint32 and order exactly like the criteria: r² as its float bits, and θ as
//   the float bits of tan²θ for θ <= 90°, or 2^31 + the bits of cot²θ beyond: float32
//   ratios of float32 products, so accurate to a few ulps at every angle, no sqrt;
// - medians: the histogram gives the bins of the middle ranks, a vectorised pass packs
//   the keys inside those bins, nth_element finishes on the few of them.
// Measured in benchmarks/bench_covisibility.py; see docs/core.md for what was tried.

// angle key bins: each half (θ <= 90°, θ > 90°) keeps tan² or cot² in [2^-40, 2^40) at 64
// bins per octave; values beyond share the end bins of their half.
constexpr int SHIFT_A2 = 17, HALF_A2 = 80 << (23 - SHIFT_A2), NB_A2 = 2 * HALF_A2;
constexpr uint32_t MIN_A2_BITS = 87u << 23;  // 2^-40 as float32

inline uint32_t bits_of(float f) {
  uint32_t u;
  std::memcpy(&u, &f, sizeof u);
  return u;
}
inline float float_of(uint32_t u) {
  float f;
  std::memcpy(&f, &u, sizeof f);
  return f;
}
inline int bin_ratio_key(uint32_t k) {  // k: bits of r² >= 1
  return clamp_bin(static_cast<int64_t>(k >> SHIFT_R) - (ONE_BITS >> SHIFT_R), NB_R);
}
inline int bin_angle_key(uint32_t k) {
  const int half = static_cast<int>(k >> 31);
  return half * HALF_A2 + clamp_bin(static_cast<int64_t>((k & 0x7fffffffu) >> SHIFT_A2) - (MIN_A2_BITS >> SHIFT_A2), HALF_A2);
}
double ratio_of_key(uint32_t k) { return std::sqrt(static_cast<double>(float_of(k))); }
double angle_of_key(uint32_t k) {  // degrees: θ = atan(tan θ), or 90° + atan(|cot θ|) beyond 90°
  const double a = std::atan(std::sqrt(static_cast<double>(float_of(k & 0x7fffffffu)))) * (180.0 / M_PI);
  return k >> 31 ? 90.0 + a : a;
}

template <bool NORMALS>
int64_t direction_avx2(const float* __restrict ds, const float* __restrict dd, const float* __restrict ns,
                       const double* pd, int64_t Hs, int64_t Ws, int64_t Hd, int64_t Wd, double tau_,
                       double sin_eps_, uint8_t* __restrict lab, uint32_t* __restrict rk, uint32_t* __restrict ak,
                       int64_t n, int32_t* __restrict hr, int32_t* __restrict ha, int32_t* __restrict br,
                       int32_t* __restrict ba, float* __restrict rowbuf) {
  float p[21];
  for (int i = 0; i < 21; ++i) p[i] = static_cast<float>(pd[i]);
  const float inf_s = std::numeric_limits<float>::infinity();
  const __m256 a0 = _mm256_set1_ps(p[0]), a3 = _mm256_set1_ps(p[3]), a6 = _mm256_set1_ps(p[6]);
  const __m256 tx = _mm256_set1_ps(p[9]), ty = _mm256_set1_ps(p[10]), tz = _mm256_set1_ps(p[11]);
  const __m256 fx = _mm256_set1_ps(p[12]), sk = _mm256_set1_ps(p[13]), cx = _mm256_set1_ps(p[14]);
  const __m256 fy = _mm256_set1_ps(p[15]), cy = _mm256_set1_ps(p[16]), c = _mm256_set1_ps(p[17]);
  const __m256 r20 = _mm256_set1_ps(p[18]), r21 = _mm256_set1_ps(p[19]), r22 = _mm256_set1_ps(p[20]);
  const float tau_s = static_cast<float>(tau_), sin_eps_s = static_cast<float>(sin_eps_);
  const __m256 tau = _mm256_set1_ps(tau_s), sin_eps = _mm256_set1_ps(sin_eps_s);
  const float e = static_cast<float>(BORDER_TOL_PX), um = static_cast<float>(Wd - 1), vm = static_cast<float>(Hd - 1);
  const __m256 lo = _mm256_set1_ps(-e), umax = _mm256_set1_ps(um), vmax = _mm256_set1_ps(vm);
  const __m256 umax_e = _mm256_set1_ps(um + e), vmax_e = _mm256_set1_ps(vm + e);
  const __m256 zero = _mm256_setzero_ps(), one = _mm256_set1_ps(1.0f), vinf = _mm256_set1_ps(inf_s);
  const __m256 absmask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  const __m256i iu_max = _mm256_set1_epi32(static_cast<int32_t>(Wd - 2)),
                iv_max = _mm256_set1_epi32(static_cast<int32_t>(Hd - 2)), wd = _mm256_set1_epi32(static_cast<int32_t>(Wd));
  const __m256 lane = _mm256_setr_ps(0, 1, 2, 3, 4, 5, 6, 7);
  // AoS -> SoA of 8 normals: two blends of the three loads, then one permute per component
  const __m256i px = _mm256_setr_epi32(0, 3, 6, 1, 4, 7, 2, 5), py = _mm256_setr_epi32(1, 4, 7, 2, 5, 0, 3, 6),
                pz = _mm256_setr_epi32(2, 5, 0, 3, 6, 1, 4, 7);
  const uint64_t ONES = 0x0101010101010101ull;
  const __m256i sign = _mm256_set1_epi32(static_cast<int32_t>(0x80000000u));
  const __m256i base_r = _mm256_set1_epi32(ONE_BITS >> SHIFT_R), top_r = _mm256_set1_epi32(NB_R - 1);
  const __m256i base_a = _mm256_set1_epi32(MIN_A2_BITS >> SHIFT_A2), top_a = _mm256_set1_epi32(HALF_A2 - 1);
  const __m256i half_a = _mm256_set1_epi32(HALF_A2);
  const __m256i copy_r = _mm256_setr_epi32(0, NB_R, 2 * NB_R, 3 * NB_R, 0, NB_R, 2 * NB_R, 3 * NB_R);
  const __m256i copy_a = _mm256_setr_epi32(0, NB_A2, 2 * NB_A2, 3 * NB_A2, 0, NB_A2, 2 * NB_A2, 3 * NB_A2);
  static_assert(NCOPY == 4, "copy_r / copy_a spell out 4 copies");
  const int64_t W8 = Ws & ~int64_t(7);
  auto valid_of = [&](__m256 g) { return _mm256_and_ps(_mm256_cmp_ps(g, zero, _CMP_GT_OQ), _mm256_cmp_ps(g, vinf, _CMP_LT_OQ)); };
  // the taps (o, o+1) and (o+W, o+W+1) of one pixel: two 8-byte loads into one register
  const float* dd_below = dd + Wd;
  auto taps4 = [&](uint32_t o) {
    return _mm_loadh_pi(_mm_castpd_ps(_mm_load_sd(reinterpret_cast<const double*>(dd + o))),
                        reinterpret_cast<const __m64*>(dd_below + o));
  };
  const __m256i lane_bit = _mm256_setr_epi32(1, 2, 4, 8, 16, 32, 64, 128);
  // row buffers between the two stages: per pixel tap offset, weights and 1 / z; per block masks
  uint32_t* off_row = reinterpret_cast<uint32_t*>(rowbuf);
  float* fu_row = rowbuf + (Ws + 16);
  float* fv_row = fu_row + (Ws + 16);
  float* iz_row = fv_row + (Ws + 16);
  uint8_t* in_row = reinterpret_cast<uint8_t*>(iz_row + (Ws + 16));
  uint8_t* valid_row = in_row + (Ws / 8 + 1);
  warm(dd, Hd * Wd);
  for (int64_t v = 0; v < Hs; ++v) {
    const float dv = static_cast<float>(v);
    const float bxs = p[1] * dv + p[2], bys = p[4] * dv + p[5], bzs = p[7] * dv + p[8];
    const __m256 bx = _mm256_set1_ps(bxs), by = _mm256_set1_ps(bys), bz = _mm256_set1_ps(bzs);
    const float* drow = ds + v * Ws;
    const float* nrow = NORMALS ? ns + 3 * v * Ws : nullptr;
    uint8_t* lrow = lab + v * Ws;
    uint32_t* __restrict rrow = rk + n;  // this row's keys go here, packed
    uint32_t* __restrict krow = ak + n;
    int64_t m = 0;
    // stage 1: project each block, label those outside, keep where the others land (two
    // stages keep each loop's dependency chain short, see direction_avx512)
    for (int64_t u = 0; u < W8; u += 8) {
      if (NORMALS) {
        _mm_prefetch(reinterpret_cast<const char*>(nrow + 3 * Ws + 3 * u), _MM_HINT_T0);
        _mm_prefetch(reinterpret_cast<const char*>(nrow + 3 * Ws + 3 * u + 16), _MM_HINT_T0);
      }
      if ((u & 8) == 0) _mm_prefetch(reinterpret_cast<const char*>(drow + Ws + u), _MM_HINT_T0);
      const __m256 d0 = _mm256_loadu_ps(drow + u);
      const __m256 valid = valid_of(d0);
      const __m256 d = _mm256_blendv_ps(one, d0, valid);  // keeps the arithmetic finite
      const __m256 du = _mm256_add_ps(_mm256_set1_ps(static_cast<float>(u)), lane);
      const __m256 x = _mm256_fmadd_ps(d, _mm256_fmadd_ps(a0, du, bx), tx);
      const __m256 y = _mm256_fmadd_ps(d, _mm256_fmadd_ps(a3, du, by), ty);
      const __m256 z = _mm256_fmadd_ps(d, _mm256_fmadd_ps(a6, du, bz), tz);
      const __m256 iz = _mm256_div_ps(one, z);
      const __m256 u2 = _mm256_fmadd_ps(_mm256_fmadd_ps(fx, x, _mm256_mul_ps(sk, y)), iz, cx);
      const __m256 v2 = _mm256_fmadd_ps(_mm256_mul_ps(fy, y), iz, cy);
      __m256 inside = _mm256_and_ps(valid, _mm256_cmp_ps(z, zero, _CMP_GT_OQ));
      inside = _mm256_and_ps(inside, _mm256_and_ps(_mm256_cmp_ps(u2, lo, _CMP_GE_OQ), _mm256_cmp_ps(u2, umax_e, _CMP_LE_OQ)));
      inside = _mm256_and_ps(inside, _mm256_and_ps(_mm256_cmp_ps(v2, lo, _CMP_GE_OQ), _mm256_cmp_ps(v2, vmax_e, _CMP_LE_OQ)));
      const uint32_t mi = _mm256_movemask_ps(inside), mv = _mm256_movemask_ps(valid);
      in_row[u / 8] = static_cast<uint8_t>(mi);
      valid_row[u / 8] = static_cast<uint8_t>(mv);
      if (mi == 0) {  // the whole block is outside (or has no depth): nothing to sample
        const uint64_t lab_base = 3 * _pdep_u64(~mv & 0xffu, ONES);
        std::memcpy(lrow + u, &lab_base, 8);
        continue;
      }
      // bilinear taps, clamped so that a sample on the last row / column stays inside
      const __m256 uc = _mm256_min_ps(_mm256_max_ps(_mm256_and_ps(inside, u2), zero), umax);
      const __m256 vc = _mm256_min_ps(_mm256_max_ps(_mm256_and_ps(inside, v2), zero), vmax);
      const __m256i iu = _mm256_min_epi32(_mm256_cvttps_epi32(uc), iu_max);
      const __m256i iv = _mm256_min_epi32(_mm256_cvttps_epi32(vc), iv_max);
      _mm256_storeu_ps(fu_row + u, _mm256_sub_ps(uc, _mm256_cvtepi32_ps(iu)));
      _mm256_storeu_ps(fv_row + u, _mm256_sub_ps(vc, _mm256_cvtepi32_ps(iv)));
      _mm256_storeu_ps(iz_row + u, iz);
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(off_row + u), _mm256_add_epi32(_mm256_mullo_epi32(iv, wd), iu));
    }
    // stage 2: sample, test, label and key the blocks that have pixels inside
    for (int64_t u = 0; u < W8; u += 8) {
      const uint32_t mi = in_row[u / 8];
      if (mi == 0) continue;
      const uint32_t mv = valid_row[u / 8];
      // label bytes: 1 per inside pixel, +1 if co-visible (below), 3 without depth
      const uint64_t lab_base = _pdep_u64(mi, ONES) + 3 * _pdep_u64(~mv & 0xffu, ONES);
      const __m256 d0 = _mm256_loadu_ps(drow + u);
      const __m256 d = _mm256_blendv_ps(one, d0, valid_of(d0));
      const __m256 du = _mm256_add_ps(_mm256_set1_ps(static_cast<float>(u)), lane);
      const __m256 x = _mm256_fmadd_ps(d, _mm256_fmadd_ps(a0, du, bx), tx);
      const __m256 y = _mm256_fmadd_ps(d, _mm256_fmadd_ps(a3, du, by), ty);
      const __m256 z = _mm256_fmadd_ps(d, _mm256_fmadd_ps(a6, du, bz), tz);
      const __m256 iz = _mm256_loadu_ps(iz_row + u);
      const __m256 fu = _mm256_loadu_ps(fu_row + u), fv = _mm256_loadu_ps(fv_row + u);
      const __m256 inside = _mm256_castsi256_ps(_mm256_cmpeq_epi32(
          _mm256_and_si256(_mm256_set1_epi32(static_cast<int32_t>(mi)), lane_bit), lane_bit));
      const uint32_t* off = off_row + u;
      const __m256 A0 = _mm256_insertf128_ps(_mm256_castps128_ps256(taps4(off[0])), taps4(off[4]), 1);
      const __m256 A1 = _mm256_insertf128_ps(_mm256_castps128_ps256(taps4(off[1])), taps4(off[5]), 1);
      const __m256 A2 = _mm256_insertf128_ps(_mm256_castps128_ps256(taps4(off[2])), taps4(off[6]), 1);
      const __m256 A3 = _mm256_insertf128_ps(_mm256_castps128_ps256(taps4(off[3])), taps4(off[7]), 1);
      const __m256d t0 = _mm256_castps_pd(_mm256_unpacklo_ps(A0, A1)), t1 = _mm256_castps_pd(_mm256_unpackhi_ps(A0, A1));
      const __m256d t2 = _mm256_castps_pd(_mm256_unpacklo_ps(A2, A3)), t3 = _mm256_castps_pd(_mm256_unpackhi_ps(A2, A3));
      const __m256 g00 = _mm256_castpd_ps(_mm256_unpacklo_pd(t0, t2)), g01 = _mm256_castpd_ps(_mm256_unpackhi_pd(t0, t2));
      const __m256 g10 = _mm256_castpd_ps(_mm256_unpacklo_pd(t1, t3)), g11 = _mm256_castpd_ps(_mm256_unpackhi_pd(t1, t3));
      // an invalid tap: NaN or inf make the sample NaN or inf, which fails the depth test below;
      // zero or negative depth is caught here (a NaN in the min chain also yields false)
      const __m256 taps = _mm256_cmp_ps(_mm256_min_ps(_mm256_min_ps(g00, g01), _mm256_min_ps(g10, g11)), zero, _CMP_GT_OQ);
      const __m256 wu = _mm256_sub_ps(one, fu), wv = _mm256_sub_ps(one, fv);
      const __m256 top = _mm256_fmadd_ps(wu, g00, _mm256_mul_ps(fu, g01));
      const __m256 bot = _mm256_fmadd_ps(wu, g10, _mm256_mul_ps(fu, g11));
      const __m256 d2s = _mm256_fmadd_ps(wv, top, _mm256_mul_ps(fv, bot));
      const __m256 d_hat = _mm256_fmsub_ps(_mm256_mul_ps(d2s, _mm256_add_ps(d, c)), iz, c);
      const __m256 close = _mm256_cmp_ps(_mm256_and_ps(_mm256_sub_ps(d_hat, d), absmask), _mm256_mul_ps(tau, d), _CMP_LE_OQ);
      __m256 covis = _mm256_and_ps(_mm256_and_ps(inside, taps), close);
      if (NORMALS) {
        const float* nq = nrow + 3 * u;
        const __m256 n0 = _mm256_loadu_ps(nq), n1 = _mm256_loadu_ps(nq + 8), n2 = _mm256_loadu_ps(nq + 16);
        const __m256 nx = _mm256_permutevar8x32_ps(_mm256_blend_ps(_mm256_blend_ps(n0, n1, 0x92), n2, 0x24), px);
        const __m256 ny = _mm256_permutevar8x32_ps(_mm256_blend_ps(_mm256_blend_ps(n0, n1, 0x24), n2, 0x49), py);
        const __m256 nz = _mm256_permutevar8x32_ps(_mm256_blend_ps(_mm256_blend_ps(n0, n1, 0x49), n2, 0x92), pz);
        const __m256 rn = _mm256_fmadd_ps(r22, nz, _mm256_fmadd_ps(r21, ny, _mm256_mul_ps(r20, nx)));
        covis = _mm256_andnot_ps(_mm256_cmp_ps(rn, sin_eps, _CMP_GT_OQ), covis);  // a NaN normal does not fail
      }
      const uint32_t mc = _mm256_movemask_ps(covis);
      const uint64_t cov_bytes = _pdep_u64(mc, ONES);
      const uint64_t labels = lab_base + cov_bytes;
      std::memcpy(lrow + u, &labels, 8);
      // pack the co-visible lanes to the front: byte k of `sel` is the k-th co-visible lane
      const uint64_t sel = _pext_u64(0x0706050403020100ull, cov_bytes * 0xff);
      const __m256i perm = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(static_cast<long long>(sel)));
      if (mc != 0) {
        // criteria keys (see bins_of_keys): r² from the distances to the two centres,
        // |X1| = |X2 - t| and |X1 - c2| = |X2|; tan²θ or cot²θ of the angle between them
        const __m256 ex = _mm256_sub_ps(x, tx), ey = _mm256_sub_ps(y, ty), ez = _mm256_sub_ps(z, tz);
        const __m256 q2 = _mm256_fmadd_ps(z, z, _mm256_fmadd_ps(y, y, _mm256_mul_ps(x, x)));
        const __m256 q1 = _mm256_fmadd_ps(ez, ez, _mm256_fmadd_ps(ey, ey, _mm256_mul_ps(ex, ex)));
        const __m256 r2 = _mm256_div_ps(_mm256_max_ps(q1, q2), _mm256_min_ps(q1, q2));
        const __m256 crx = _mm256_fmsub_ps(y, tz, _mm256_mul_ps(z, ty));
        const __m256 cry = _mm256_fmsub_ps(z, tx, _mm256_mul_ps(x, tz));
        const __m256 crz = _mm256_fmsub_ps(x, ty, _mm256_mul_ps(y, tx));
        const __m256 cr2 = _mm256_fmadd_ps(crz, crz, _mm256_fmadd_ps(cry, cry, _mm256_mul_ps(crx, crx)));
        const __m256 dot = _mm256_fmadd_ps(z, ez, _mm256_fmadd_ps(y, ey, _mm256_mul_ps(x, ex)));
        const __m256 dot2 = _mm256_mul_ps(dot, dot);
        const __m256 acute = _mm256_cmp_ps(dot, zero, _CMP_GE_OQ);
        const __m256 ta = _mm256_div_ps(_mm256_blendv_ps(dot2, cr2, acute), _mm256_blendv_ps(cr2, dot2, acute));
        const __m256i kr = _mm256_castps_si256(r2);
        const __m256i ka = _mm256_or_si256(_mm256_castps_si256(ta), _mm256_andnot_si256(_mm256_castps_si256(acute), sign));
        // histogram bins (copy = lane % NCOPY, so that neighbouring pixels count in different copies)
        const __m256i bin_r = _mm256_add_epi32(copy_r, _mm256_min_epi32(_mm256_max_epi32(
            _mm256_sub_epi32(_mm256_srli_epi32(kr, SHIFT_R), base_r), _mm256_setzero_si256()), top_r));
        const __m256i bin_a = _mm256_add_epi32(_mm256_add_epi32(copy_a, _mm256_and_si256(_mm256_srai_epi32(ka, 31), half_a)),
            _mm256_min_epi32(_mm256_max_epi32(_mm256_sub_epi32(_mm256_srli_epi32(_mm256_andnot_si256(sign, ka), SHIFT_A2), base_a),
                                              _mm256_setzero_si256()), top_a));
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(rrow + m), _mm256_permutevar8x32_epi32(kr, perm));
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(krow + m), _mm256_permutevar8x32_epi32(ka, perm));
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(br + m), _mm256_permutevar8x32_epi32(bin_r, perm));
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(ba + m), _mm256_permutevar8x32_epi32(bin_a, perm));
        m += _mm_popcnt_u32(mc);
      }
    }
    for (int64_t u = W8; u < Ws; ++u) {  // the last Ws % 8 pixels, one at a time, the same tests
      const float d0 = drow[u];
      const bool valid = (d0 > 0) & (d0 < inf_s);
      const float d = valid ? d0 : 1.0f, du = static_cast<float>(u);
      const float x = d * (p[0] * du + bxs) + p[9], y = d * (p[3] * du + bys) + p[10], z = d * (p[6] * du + bzs) + p[11];
      const float iz = 1.0f / z;
      const float u2 = (p[12] * x + p[13] * y) * iz + p[14], v2 = p[15] * y * iz + p[16];
      const bool inside = valid & (z > 0) & (u2 >= -e) & (u2 <= um + e) & (v2 >= -e) & (v2 <= vm + e);
      float uc = inside ? u2 : 0.0f, vc = inside ? v2 : 0.0f;
      uc = uc < 0 ? 0.0f : (uc > um ? um : uc);
      vc = vc < 0 ? 0.0f : (vc > vm ? vm : vc);
      const int32_t iu = std::min(static_cast<int32_t>(uc), static_cast<int32_t>(Wd - 2));
      const int32_t iv = std::min(static_cast<int32_t>(vc), static_cast<int32_t>(Hd - 2));
      const float fu = uc - static_cast<float>(iu), fv = vc - static_cast<float>(iv);
      const float* g = dd + (static_cast<int64_t>(iv) * Wd + iu);
      const float g00 = g[0], g01 = g[1], g10 = g[Wd], g11 = g[Wd + 1];
      const bool taps = (g00 > 0) & (g00 < inf_s) & (g01 > 0) & (g01 < inf_s) & (g10 > 0) & (g10 < inf_s) &
                        (g11 > 0) & (g11 < inf_s);
      const float d2s = (1 - fv) * ((1 - fu) * g00 + fu * g01) + fv * ((1 - fu) * g10 + fu * g11);
      const float d_hat = d2s * (d + p[17]) * iz - p[17];
      bool covis = inside & taps & (std::fabs(d_hat - d) <= tau_s * d);
      if (NORMALS) {
        const float rn = p[18] * nrow[3 * u] + p[19] * nrow[3 * u + 1] + p[20] * nrow[3 * u + 2];
        covis = covis & !(rn > sin_eps_s);
      }
      lrow[u] = !valid ? INVALID : (!inside ? OUTSIDE : (covis ? COVISIBLE : OCCLUDED));
      if (covis) {
        const float tx_ = p[9], ty_ = p[10], tz_ = p[11];
        const float ex = x - tx_, ey = y - ty_, ez = z - tz_;
        const float q2 = x * x + y * y + z * z, q1 = ex * ex + ey * ey + ez * ez;
        const float crx = y * tz_ - z * ty_, cry = z * tx_ - x * tz_, crz = x * ty_ - y * tx_;
        const float cr2 = crx * crx + cry * cry + crz * crz, dot = x * ex + y * ey + z * ez, dot2 = dot * dot;
        const bool acute = dot >= 0;
        const uint32_t kr = bits_of(std::max(q1, q2) / std::min(q1, q2));
        const uint32_t ka = bits_of(acute ? cr2 / dot2 : dot2 / cr2) | (acute ? 0u : 0x80000000u);
        rrow[m] = kr;
        krow[m] = ka;
        br[m] = static_cast<int>(u % NCOPY) * NB_R + bin_ratio_key(kr);
        ba[m] = static_cast<int>(u % NCOPY) * NB_A2 + bin_angle_key(ka);
        ++m;
      }
    }
    for (int64_t i = 0; i < m; ++i) {
      ++hr[br[i]];
      ++ha[ba[i]];
    }
    n += m;
  }
  return n;
}

// The two middle order statistics (ranks (n-1)/2 and n/2) of the keys keys[0:n] and
// keys2[0:n2] together, given their histogram (bin_of monotone); buf has room for all
// of them + 8.
template <int (*bin_of)(uint32_t)>
void middle_pair_u32(const uint32_t* keys, int64_t n, const uint32_t* keys2, int64_t n2, const int32_t* hist, int nb,
                     uint32_t* buf, uint32_t* lo, uint32_t* hi) {
  const int64_t k_lo = (n + n2 - 1) / 2, k_hi = (n + n2) / 2;
  int64_t cum = 0, before = 0;
  int b_lo = -1, b_hi = nb - 1;
  for (int b = 0; b < nb; ++b) {
    const int64_t next = cum + hist[b];
    if (b_lo < 0 && next > k_lo) { b_lo = b; before = cum; }
    if (next > k_hi) { b_hi = b; break; }
    cum = next;
  }
  // the keys of bins [b_lo, b_hi] form one range [first, last] (bin_of is monotone):
  // binary search for its ends, then pack the keys inside it, 8 at a time
  auto first_key_of_bin_at_least = [](int b) {
    uint64_t l = 0, h = uint64_t(1) << 32;  // smallest key with bin_of(key) >= b, or 2^32
    while (l < h) {
      const uint64_t mid = (l + h) / 2;
      if (bin_of(static_cast<uint32_t>(mid)) >= b) h = mid; else l = mid + 1;
    }
    return l;
  };
  const uint32_t first = static_cast<uint32_t>(first_key_of_bin_at_least(b_lo));
  const uint32_t last = static_cast<uint32_t>(first_key_of_bin_at_least(b_hi + 1) - 1);
  const __m256i flip = _mm256_set1_epi32(static_cast<int32_t>(0x80000000u));  // unsigned order via signed compares
  const __m256i first_s = _mm256_set1_epi32(static_cast<int32_t>(first ^ 0x80000000u));
  const __m256i last_s = _mm256_set1_epi32(static_cast<int32_t>(last ^ 0x80000000u));
  const uint64_t ONES = 0x0101010101010101ull;
  int64_t m = 0;
  for (const auto& [seg, len] : {std::pair<const uint32_t*, int64_t>{keys, n}, {keys2, n2}}) {
    int64_t i = 0;
    for (; i + 8 <= len; i += 8) {
      const __m256i k = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(seg + i));
      const __m256i s = _mm256_xor_si256(k, flip);
      const __m256i out = _mm256_or_si256(_mm256_cmpgt_epi32(first_s, s), _mm256_cmpgt_epi32(s, last_s));
      const uint32_t mask = ~_mm256_movemask_ps(_mm256_castsi256_ps(out)) & 0xffu;  // first <= k <= last
      const uint64_t sel = _pext_u64(0x0706050403020100ull, _pdep_u64(mask, ONES) * 0xff);
      const __m256i perm = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(static_cast<long long>(sel)));
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(buf + m), _mm256_permutevar8x32_epi32(k, perm));
      m += _mm_popcnt_u32(mask);
    }
    for (; i < len; ++i) {
      buf[m] = seg[i];
      m += (seg[i] >= first) & (seg[i] <= last);
    }
  }
  const int64_t j = k_lo - before;
  std::nth_element(buf, buf + j, buf + m);
  *lo = buf[j];
  *hi = k_hi == k_lo ? *lo : *std::min_element(buf + j + 1, buf + m);
}

#if RUBIK_AVX512
// ======================================================================================
// float32 on AVX-512 (F, BW, VL, DQ): the AVX2 kernel's algorithm, 16 pixels at a time,
// with the tests in mask registers, labels written from masks, co-visible keys packed
// with compress, and the last W % 16 pixels of a row done by the same code under a mask.
template <bool NORMALS>
int64_t direction_avx512(const float* __restrict ds, const float* __restrict dd, const float* __restrict ns,
                         const double* pd, int64_t Hs, int64_t Ws, int64_t Hd, int64_t Wd, double tau_,
                         double sin_eps_, uint8_t* __restrict lab, uint32_t* __restrict rk,
                         uint32_t* __restrict ak, int64_t n, int32_t* __restrict hr, int32_t* __restrict ha,
                         int32_t* __restrict br, int32_t* __restrict ba, float* __restrict rowbuf) {
  float p[21];
  for (int i = 0; i < 21; ++i) p[i] = static_cast<float>(pd[i]);
  const __m512 a0 = _mm512_set1_ps(p[0]), a3 = _mm512_set1_ps(p[3]), a6 = _mm512_set1_ps(p[6]);
  const __m512 tx = _mm512_set1_ps(p[9]), ty = _mm512_set1_ps(p[10]), tz = _mm512_set1_ps(p[11]);
  const __m512 fx = _mm512_set1_ps(p[12]), sk = _mm512_set1_ps(p[13]), cx = _mm512_set1_ps(p[14]);
  const __m512 fy = _mm512_set1_ps(p[15]), cy = _mm512_set1_ps(p[16]), c = _mm512_set1_ps(p[17]);
  const __m512 r20 = _mm512_set1_ps(p[18]), r21 = _mm512_set1_ps(p[19]), r22 = _mm512_set1_ps(p[20]);
  const __m512 tau = _mm512_set1_ps(static_cast<float>(tau_)), sin_eps = _mm512_set1_ps(static_cast<float>(sin_eps_));
  const float e = static_cast<float>(BORDER_TOL_PX), um = static_cast<float>(Wd - 1), vm = static_cast<float>(Hd - 1);
  const __m512 lo = _mm512_set1_ps(-e), umax = _mm512_set1_ps(um), vmax = _mm512_set1_ps(vm);
  const __m512 umax_e = _mm512_set1_ps(um + e), vmax_e = _mm512_set1_ps(vm + e);
  const __m512 zero = _mm512_setzero_ps(), one = _mm512_set1_ps(1.0f);
  const __m512 vinf = _mm512_set1_ps(std::numeric_limits<float>::infinity());
  const __m512i iu_max = _mm512_set1_epi32(static_cast<int32_t>(Wd - 2)),
                iv_max = _mm512_set1_epi32(static_cast<int32_t>(Hd - 2)), wd = _mm512_set1_epi32(static_cast<int32_t>(Wd));
  const __m512 lane = _mm512_setr_ps(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
  // AoS -> SoA of 16 normals (48 floats in three registers): component c of pixel k is
  // element 3k + c; a two-source permute takes those below 32, a masked one the rest
  alignas(64) int32_t nidx[3][16];
  uint16_t nhigh[3] = {0, 0, 0};
  for (int cc = 0; cc < 3; ++cc)
    for (int k = 0; k < 16; ++k) {
      const int j = 3 * k + cc;
      nidx[cc][k] = j < 32 ? j : j - 32;
      if (j >= 32) nhigh[cc] |= static_cast<uint16_t>(1u << k);
    }
  const __m512i nx_i = _mm512_load_si512(nidx[0]), ny_i = _mm512_load_si512(nidx[1]), nz_i = _mm512_load_si512(nidx[2]);
  const __m512i sign = _mm512_set1_epi32(static_cast<int32_t>(0x80000000u));
  const __m512i base_r = _mm512_set1_epi32(ONE_BITS >> SHIFT_R), top_r = _mm512_set1_epi32(NB_R - 1);
  const __m512i base_a = _mm512_set1_epi32(MIN_A2_BITS >> SHIFT_A2), top_a = _mm512_set1_epi32(HALF_A2 - 1);
  const __m512i half_a = _mm512_set1_epi32(HALF_A2), izero = _mm512_setzero_si512();
  static_assert(NCOPY == 4, "copy_r / copy_a spell out 4 copies");
  const __m512i copy_r = _mm512_setr_epi32(0, NB_R, 2 * NB_R, 3 * NB_R, 0, NB_R, 2 * NB_R, 3 * NB_R, 0, NB_R,
                                           2 * NB_R, 3 * NB_R, 0, NB_R, 2 * NB_R, 3 * NB_R);
  const __m512i copy_a = _mm512_setr_epi32(0, NB_A2, 2 * NB_A2, 3 * NB_A2, 0, NB_A2, 2 * NB_A2, 3 * NB_A2, 0, NB_A2,
                                           2 * NB_A2, 3 * NB_A2, 0, NB_A2, 2 * NB_A2, 3 * NB_A2);
  const __m128i ones8 = _mm_set1_epi8(1), threes8 = _mm_set1_epi8(3);
  // the taps (o, o+1) and (o+W, o+W+1) of one pixel: two 8-byte loads into one register
  const float* dd_below = dd + Wd;
  auto taps4 = [&](uint32_t o) {
    return _mm_loadh_pi(_mm_castpd_ps(_mm_load_sd(reinterpret_cast<const double*>(dd + o))),
                        reinterpret_cast<const __m64*>(dd_below + o));
  };
  auto quad4 = [&](const uint32_t* o) {  // pixels o[0], o[4], o[8], o[12] in the four 128-bit blocks
    __m512 z = _mm512_castps128_ps512(taps4(o[0]));
    z = _mm512_insertf32x4(z, taps4(o[4]), 1);
    z = _mm512_insertf32x4(z, taps4(o[8]), 2);
    return _mm512_insertf32x4(z, taps4(o[12]), 3);
  };
  // row buffers between the two stages: per pixel tap offset, weights and 1 / z; per block masks
  uint32_t* off_row = reinterpret_cast<uint32_t*>(rowbuf);
  float* fu_row = rowbuf + (Ws + 16);
  float* fv_row = fu_row + (Ws + 16);
  float* iz_row = fv_row + (Ws + 16);
  __mmask16* in_row = reinterpret_cast<__mmask16*>(iz_row + (Ws + 16));
  __mmask16* valid_row = in_row + (Ws / 16 + 1);
  warm(dd, Hd * Wd);
  for (int64_t v = 0; v < Hs; ++v) {
    const float dv = static_cast<float>(v);
    const __m512 bx = _mm512_set1_ps(p[1] * dv + p[2]), by = _mm512_set1_ps(p[4] * dv + p[5]),
                 bz = _mm512_set1_ps(p[7] * dv + p[8]);
    const float* drow = ds + v * Ws;
    const float* nrow = NORMALS ? ns + 3 * v * Ws : nullptr;
    uint8_t* lrow = lab + v * Ws;
    uint32_t* __restrict rrow = rk + n;  // this row's keys go here, packed
    uint32_t* __restrict krow = ak + n;
    int64_t m = 0;
    // stage 1: project each block, label those outside, keep where the others land; the
    // two stages keep each loop's dependency chain short enough for the out-of-order
    // window to overlap many blocks (the fused loop was bound by its latency)
    for (int64_t u = 0; u < Ws; u += 16) {
      const int64_t left = Ws - u;
      const __mmask16 lanes = left >= 16 ? __mmask16(0xffff) : static_cast<__mmask16>((1u << left) - 1);
      if (NORMALS) {  // the next row, while this one is computed
        _mm_prefetch(reinterpret_cast<const char*>(nrow + 3 * Ws + 3 * u), _MM_HINT_T0);
        _mm_prefetch(reinterpret_cast<const char*>(nrow + 3 * Ws + 3 * u + 16), _MM_HINT_T0);
        _mm_prefetch(reinterpret_cast<const char*>(nrow + 3 * Ws + 3 * u + 32), _MM_HINT_T0);
      }
      _mm_prefetch(reinterpret_cast<const char*>(drow + Ws + u), _MM_HINT_T0);
      const __m512 d0 = _mm512_maskz_loadu_ps(lanes, drow + u);  // lanes past the row: 0 = no depth
      const __mmask16 valid = _mm512_mask_cmp_ps_mask(_mm512_cmp_ps_mask(d0, zero, _CMP_GT_OQ), d0, vinf, _CMP_LT_OQ);
      const __m512 d = _mm512_mask_blend_ps(valid, one, d0);  // keeps the arithmetic finite
      const __m512 du = _mm512_add_ps(_mm512_set1_ps(static_cast<float>(u)), lane);
      const __m512 x = _mm512_fmadd_ps(d, _mm512_fmadd_ps(a0, du, bx), tx);
      const __m512 y = _mm512_fmadd_ps(d, _mm512_fmadd_ps(a3, du, by), ty);
      const __m512 z = _mm512_fmadd_ps(d, _mm512_fmadd_ps(a6, du, bz), tz);
      const __m512 iz = _mm512_div_ps(one, z);
      const __m512 u2 = _mm512_fmadd_ps(_mm512_fmadd_ps(fx, x, _mm512_mul_ps(sk, y)), iz, cx);
      const __m512 v2 = _mm512_fmadd_ps(_mm512_mul_ps(fy, y), iz, cy);
      __mmask16 inside = _mm512_mask_cmp_ps_mask(valid, z, zero, _CMP_GT_OQ);
      inside = _mm512_mask_cmp_ps_mask(inside, u2, lo, _CMP_GE_OQ);
      inside = _mm512_mask_cmp_ps_mask(inside, u2, umax_e, _CMP_LE_OQ);
      inside = _mm512_mask_cmp_ps_mask(inside, v2, lo, _CMP_GE_OQ);
      inside = _mm512_mask_cmp_ps_mask(inside, v2, vmax_e, _CMP_LE_OQ);
      // label bytes: 1 per inside pixel, +1 if co-visible (below), 3 without depth
      const __m128i lab_base = _mm_add_epi8(_mm_maskz_mov_epi8(inside, ones8), _mm_maskz_mov_epi8(~valid, threes8));
      in_row[u / 16] = inside;
      valid_row[u / 16] = valid;
      if (inside == 0) {  // the whole block is outside (or has no depth): nothing to sample
        _mm_mask_storeu_epi8(lrow + u, lanes, lab_base);
        continue;
      }
      // bilinear taps, clamped so that a sample on the last row / column stays inside
      const __m512 uc = _mm512_min_ps(_mm512_max_ps(_mm512_maskz_mov_ps(inside, u2), zero), umax);
      const __m512 vc = _mm512_min_ps(_mm512_max_ps(_mm512_maskz_mov_ps(inside, v2), zero), vmax);
      const __m512i iu = _mm512_min_epi32(_mm512_cvttps_epi32(uc), iu_max);
      const __m512i iv = _mm512_min_epi32(_mm512_cvttps_epi32(vc), iv_max);
      _mm512_storeu_ps(fu_row + u, _mm512_sub_ps(uc, _mm512_cvtepi32_ps(iu)));
      _mm512_storeu_ps(fv_row + u, _mm512_sub_ps(vc, _mm512_cvtepi32_ps(iv)));
      _mm512_storeu_ps(iz_row + u, iz);
      _mm512_storeu_si512(off_row + u, _mm512_add_epi32(_mm512_mullo_epi32(iv, wd), iu));
    }
    // stage 2: sample, test, label and key the blocks that have pixels inside
    for (int64_t u = 0; u < Ws; u += 16) {
      const __mmask16 inside = in_row[u / 16];
      if (inside == 0) continue;
      const __mmask16 valid = valid_row[u / 16];
      const int64_t left = Ws - u;
      const __mmask16 lanes = left >= 16 ? __mmask16(0xffff) : static_cast<__mmask16>((1u << left) - 1);
      const __m512 d = _mm512_mask_blend_ps(valid, one, _mm512_maskz_loadu_ps(lanes, drow + u));
      const __m512 du = _mm512_add_ps(_mm512_set1_ps(static_cast<float>(u)), lane);
      const __m512 x = _mm512_fmadd_ps(d, _mm512_fmadd_ps(a0, du, bx), tx);
      const __m512 y = _mm512_fmadd_ps(d, _mm512_fmadd_ps(a3, du, by), ty);
      const __m512 z = _mm512_fmadd_ps(d, _mm512_fmadd_ps(a6, du, bz), tz);
      const __m512 iz = _mm512_loadu_ps(iz_row + u);
      const __m512 fu = _mm512_loadu_ps(fu_row + u), fv = _mm512_loadu_ps(fv_row + u);
      const uint32_t* off = off_row + u;
      const __m128i lab_base = _mm_add_epi8(_mm_maskz_mov_epi8(inside, ones8), _mm_maskz_mov_epi8(~valid, threes8));
      const __m512 A0 = quad4(off), A1 = quad4(off + 1), A2 = quad4(off + 2), A3 = quad4(off + 3);
      const __m512d t0 = _mm512_castps_pd(_mm512_unpacklo_ps(A0, A1)), t1 = _mm512_castps_pd(_mm512_unpackhi_ps(A0, A1));
      const __m512d t2 = _mm512_castps_pd(_mm512_unpacklo_ps(A2, A3)), t3 = _mm512_castps_pd(_mm512_unpackhi_ps(A2, A3));
      const __m512 g00 = _mm512_castpd_ps(_mm512_unpacklo_pd(t0, t2)), g01 = _mm512_castpd_ps(_mm512_unpackhi_pd(t0, t2));
      const __m512 g10 = _mm512_castpd_ps(_mm512_unpacklo_pd(t1, t3)), g11 = _mm512_castpd_ps(_mm512_unpackhi_pd(t1, t3));
      // an invalid tap: NaN or inf make the sample NaN or inf, which fails the depth test below;
      // zero or negative depth is caught here (a NaN in the min chain also yields false)
      const __mmask16 taps = _mm512_mask_cmp_ps_mask(
          inside, _mm512_min_ps(_mm512_min_ps(g00, g01), _mm512_min_ps(g10, g11)), zero, _CMP_GT_OQ);
      const __m512 wu = _mm512_sub_ps(one, fu), wv = _mm512_sub_ps(one, fv);
      const __m512 top = _mm512_fmadd_ps(wu, g00, _mm512_mul_ps(fu, g01));
      const __m512 bot = _mm512_fmadd_ps(wu, g10, _mm512_mul_ps(fu, g11));
      const __m512 d2s = _mm512_fmadd_ps(wv, top, _mm512_mul_ps(fv, bot));
      const __m512 d_hat = _mm512_fmsub_ps(_mm512_mul_ps(d2s, _mm512_add_ps(d, c)), iz, c);
      __mmask16 covis = _mm512_mask_cmp_ps_mask(taps, _mm512_abs_ps(_mm512_sub_ps(d_hat, d)), _mm512_mul_ps(tau, d), _CMP_LE_OQ);
      if (NORMALS) {
        const float* nq = nrow + 3 * u;
        const int64_t nl = 3 * std::min<int64_t>(left, 16);  // floats of this block
        const __m512 n0 = _mm512_maskz_loadu_ps(nl >= 16 ? 0xffff : static_cast<__mmask16>((1u << nl) - 1), nq);
        const __m512 n1 = _mm512_maskz_loadu_ps(nl >= 32 ? 0xffff : (nl <= 16 ? 0 : static_cast<__mmask16>((1u << (nl - 16)) - 1)), nq + 16);
        const __m512 n2 = _mm512_maskz_loadu_ps(nl >= 48 ? 0xffff : (nl <= 32 ? 0 : static_cast<__mmask16>((1u << (nl - 32)) - 1)), nq + 32);
        const __m512 nx = _mm512_mask_permutexvar_ps(_mm512_permutex2var_ps(n0, nx_i, n1), nhigh[0], nx_i, n2);
        const __m512 ny = _mm512_mask_permutexvar_ps(_mm512_permutex2var_ps(n0, ny_i, n1), nhigh[1], ny_i, n2);
        const __m512 nz = _mm512_mask_permutexvar_ps(_mm512_permutex2var_ps(n0, nz_i, n1), nhigh[2], nz_i, n2);
        const __m512 rn = _mm512_fmadd_ps(r22, nz, _mm512_fmadd_ps(r21, ny, _mm512_mul_ps(r20, nx)));
        covis &= static_cast<__mmask16>(~_mm512_cmp_ps_mask(rn, sin_eps, _CMP_GT_OQ));  // a NaN normal does not fail
      }
      _mm_mask_storeu_epi8(lrow + u, lanes, _mm_add_epi8(lab_base, _mm_maskz_mov_epi8(covis, ones8)));
      if (covis != 0) {
        // criteria keys: r² from the distances to the two centres, |X1| = |X2 - t| and
        // |X1 - c2| = |X2|; tan²θ (cot²θ beyond 90°) of the angle between them
        const __m512 ex = _mm512_sub_ps(x, tx), ey = _mm512_sub_ps(y, ty), ez = _mm512_sub_ps(z, tz);
        const __m512 q2 = _mm512_fmadd_ps(z, z, _mm512_fmadd_ps(y, y, _mm512_mul_ps(x, x)));
        const __m512 q1 = _mm512_fmadd_ps(ez, ez, _mm512_fmadd_ps(ey, ey, _mm512_mul_ps(ex, ex)));
        const __m512 r2 = _mm512_div_ps(_mm512_max_ps(q1, q2), _mm512_min_ps(q1, q2));
        const __m512 crx = _mm512_fmsub_ps(y, tz, _mm512_mul_ps(z, ty));
        const __m512 cry = _mm512_fmsub_ps(z, tx, _mm512_mul_ps(x, tz));
        const __m512 crz = _mm512_fmsub_ps(x, ty, _mm512_mul_ps(y, tx));
        const __m512 cr2 = _mm512_fmadd_ps(crz, crz, _mm512_fmadd_ps(cry, cry, _mm512_mul_ps(crx, crx)));
        const __m512 dot = _mm512_fmadd_ps(z, ez, _mm512_fmadd_ps(y, ey, _mm512_mul_ps(x, ex)));
        const __m512 dot2 = _mm512_mul_ps(dot, dot);
        const __mmask16 acute = _mm512_cmp_ps_mask(dot, zero, _CMP_GE_OQ);
        const __m512 ta = _mm512_div_ps(_mm512_mask_blend_ps(acute, dot2, cr2), _mm512_mask_blend_ps(acute, cr2, dot2));
        const __m512i kr = _mm512_castps_si512(r2);
        const __m512i ka = _mm512_mask_or_epi32(_mm512_castps_si512(ta), static_cast<__mmask16>(~acute), _mm512_castps_si512(ta), sign);
        // histogram bins (copy = lane % NCOPY, so that neighbouring pixels count in different copies)
        const __m512i bin_r = _mm512_add_epi32(copy_r, _mm512_min_epi32(_mm512_max_epi32(
            _mm512_sub_epi32(_mm512_srli_epi32(kr, SHIFT_R), base_r), izero), top_r));
        const __m512i bin_a = _mm512_add_epi32(_mm512_add_epi32(copy_a, _mm512_and_si512(_mm512_srai_epi32(ka, 31), half_a)),
            _mm512_min_epi32(_mm512_max_epi32(_mm512_sub_epi32(_mm512_srli_epi32(_mm512_andnot_si512(sign, ka), SHIFT_A2), base_a),
                                              izero), top_a));
        _mm512_storeu_si512(rrow + m, _mm512_maskz_compress_epi32(covis, kr));
        _mm512_storeu_si512(krow + m, _mm512_maskz_compress_epi32(covis, ka));
        _mm512_storeu_si512(br + m, _mm512_maskz_compress_epi32(covis, bin_r));
        _mm512_storeu_si512(ba + m, _mm512_maskz_compress_epi32(covis, bin_a));
        m += _mm_popcnt_u32(covis);
      }
    }
    for (int64_t i = 0; i < m; ++i) {
      ++hr[br[i]];
      ++ha[ba[i]];
    }
    n += m;
  }
  return n;
}
#endif  // RUBIK_AVX512

template <int ISA, bool NORMALS>
int64_t direction_simd(const float* ds, const float* dd, const float* ns, const double* p, int64_t Hs, int64_t Ws,
                       int64_t Hd, int64_t Wd, double tau, double sin_eps, uint8_t* lab, uint32_t* rk, uint32_t* ak,
                       int64_t n, int32_t* hr, int32_t* ha, int32_t* br, int32_t* ba, float* rowbuf) {
#if RUBIK_AVX512
  if constexpr (ISA == 512)
    return direction_avx512<NORMALS>(ds, dd, ns, p, Hs, Ws, Hd, Wd, tau, sin_eps, lab, rk, ak, n, hr, ha, br, ba,
                                     rowbuf);
#endif
  return direction_avx2<NORMALS>(ds, dd, ns, p, Hs, Ws, Hd, Wd, tau, sin_eps, lab, rk, ak, n, hr, ha, br, ba, rowbuf);
}

constexpr int64_t SLACK = 16;  // vector stores of packed keys may write up to 16 lanes past the count
constexpr int64_t HIST_SIZE = NCOPY * (NB_R + NB_A2);

// One direction of one pair with the SIMD kernel ISA (2: AVX2, 512: AVX-512): labels, and
// the keys of its co-visible pixels appended at rk[n:], ak[n:] (room for Hs·Ws + SLACK more)
// and counted in hist (HIST_SIZE). Returns the new key count, or -1 without memory.
template <int ISA>
int64_t direction_f32(const float* ds, const float* dd, const float* ns, const double* P, int64_t Hs, int64_t Ws,
                      int64_t Hd, int64_t Wd, double tau, double sin_eps, uint8_t* lab, uint32_t* rk, uint32_t* ak,
                      int64_t n, int32_t* hist) {
  // one row's histogram bins of each key, and the stage buffers of a row (5 (Ws + SLACK))
  int32_t* br = thread_scratch<int32_t, 4>(7 * (Ws + SLACK));
  if (br == nullptr) return -1;
  int32_t* ba = br + Ws + SLACK;
  float* rowbuf = reinterpret_cast<float*>(ba + Ws + SLACK);
  int32_t *hr = hist, *ha = hist + NCOPY * NB_R;
  return ns ? direction_simd<ISA, true>(ds, dd, ns, P, Hs, Ws, Hd, Wd, tau, sin_eps, lab, rk, ak, n, hr, ha, br, ba, rowbuf)
            : direction_simd<ISA, false>(ds, dd, ns, P, Hs, Ws, Hd, Wd, tau, sin_eps, lab, rk, ak, n, hr, ha, br, ba, rowbuf);
}

// Median scale ratio and angle of the keys rk/ak[0:n] and rk2/ak2[0:n2] (NaN for none), from
// their summed histograms hist (+ hist2 when given; both are consumed). Returns 0, or -1.
int medians_f32(const uint32_t* rk, const uint32_t* ak, int64_t n, const uint32_t* rk2, const uint32_t* ak2,
                int64_t n2, int32_t* hist, const int32_t* hist2, double* scale, double* angle) {
  if (n + n2 == 0) {
    *scale = *angle = NAN;
    return 0;
  }
  uint32_t* buf = thread_scratch<uint32_t, 5>(n + n2 + SLACK);  // the median candidates
  if (buf == nullptr) return -1;
  if (hist2 != nullptr)
    for (int64_t i = 0; i < HIST_SIZE; ++i) hist[i] += hist2[i];
  int32_t *hr = hist, *ha = hist + NCOPY * NB_R;
  fold_copies(hr, NB_R);
  fold_copies(ha, NB_A2);
  uint32_t lo, hi;
  middle_pair_u32<bin_ratio_key>(rk, n, rk2, n2, hr, NB_R, buf, &lo, &hi);
  *scale = (ratio_of_key(lo) + ratio_of_key(hi)) / 2;
  middle_pair_u32<bin_angle_key>(ak, n, ak2, n2, ha, NB_A2, buf, &lo, &hi);
  *angle = (angle_of_key(lo) + angle_of_key(hi)) / 2;
  return 0;
}

// pair_criteria for float32 with the SIMD kernel ISA.
template <int ISA>
int pair_criteria_simd(const float* d1, const float* d2, const float* n1, const float* n2, const double* P12,
                       const double* P21, int64_t b0, int64_t b1, int64_t H1, int64_t W1, int64_t H2, int64_t W2,
                       double tau, double sin_eps, uint8_t* lab1, uint8_t* lab2, int64_t* count, double* scale,
                       double* angle) {
  const int64_t N1 = H1 * W1, N2 = H2 * W2, N = N1 + N2;
  // keys r² and θ of both directions, and their histograms
  uint32_t* rk = thread_scratch<uint32_t, 2>(2 * (N + SLACK));
  int32_t* hist = thread_scratch<int32_t, 3>(HIST_SIZE);
  if (rk == nullptr || hist == nullptr) return -1;
  uint32_t* ak = rk + N + SLACK;
  for (int64_t b = b0; b < b1; ++b) {
    std::memset(hist, 0, HIST_SIZE * sizeof(int32_t));
    int64_t n = direction_f32<ISA>(d1 + b * N1, d2 + b * N2, n1 ? n1 + 3 * b * N1 : nullptr, P12 + 21 * b, H1, W1,
                                   H2, W2, tau, sin_eps, lab1 + b * N1, rk, ak, 0, hist);
    if (n >= 0)
      n = direction_f32<ISA>(d2 + b * N2, d1 + b * N1, n2 ? n2 + 3 * b * N2 : nullptr, P21 + 21 * b, H2, W2, H1, W1,
                             tau, sin_eps, lab2 + b * N2, rk, ak, n, hist);
    if (n < 0 || medians_f32(rk, ak, n, nullptr, nullptr, 0, hist, nullptr, scale + b, angle + b) != 0) return -1;
    count[b] = n;
  }
  return 0;
}
#endif  // RUBIK_AVX2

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
RUBIK_EXPORT(rubik_pair_criteria_f32_portable, float)
RUBIK_EXPORT(rubik_pair_criteria_f64, double)

#define RUBIK_EXPORT_SIMD(NAME, ISA)                                                                   \
  extern "C" int NAME(const float* d1, const float* d2, const float* n1, const float* n2, const double* P12,   \
                      const double* P21, int64_t b0, int64_t b1, int64_t H1, int64_t W1, int64_t H2,         \
                      int64_t W2, double tau, double sin_eps, uint8_t* lab1, uint8_t* lab2, int64_t* count,  \
                      double* scale, double* angle) {                                                        \
    return pair_criteria_simd<ISA>(d1, d2, n1, n2, P12, P21, b0, b1, H1, W1, H2, W2, tau, sin_eps, lab1,     \
                                   lab2, count, scale, angle);                                               \
  }
#if RUBIK_AVX2
RUBIK_EXPORT_SIMD(rubik_pair_criteria_f32_avx2, 2)
#endif
#if RUBIK_AVX512
RUBIK_EXPORT_SIMD(rubik_pair_criteria_f32_avx512, 512)
RUBIK_EXPORT_SIMD(rubik_pair_criteria_f32, 512)
#elif RUBIK_AVX2
RUBIK_EXPORT_SIMD(rubik_pair_criteria_f32, 2)
#else
RUBIK_EXPORT(rubik_pair_criteria_f32, float)
#endif

// One direction of one pair (float32, SIMD kernels only), so that the two directions of a
// pair can run on two threads: ds / dd / ns / P / lab as for one pair above; rk, ak: room for
// Hs·Ws + 16 keys each; hist: rubik_hist_size() int32, zeroed here. Returns the number of
// co-visible pixels (their keys in rk, ak), or -1 without memory.
#define RUBIK_EXPORT_DIRECTION(NAME, ISA)                                                               \
  extern "C" int64_t NAME(const float* ds, const float* dd, const float* ns, const double* P, int64_t Hs,  \
                          int64_t Ws, int64_t Hd, int64_t Wd, double tau, double sin_eps, uint8_t* lab,      \
                          uint32_t* rk, uint32_t* ak, int32_t* hist) {                                       \
    std::memset(hist, 0, HIST_SIZE * sizeof(int32_t));                                                   \
    return direction_f32<ISA>(ds, dd, ns, P, Hs, Ws, Hd, Wd, tau, sin_eps, lab, rk, ak, 0, hist);           \
  }
#if RUBIK_AVX2
RUBIK_EXPORT_DIRECTION(rubik_direction_f32_avx2, 2)
// The criteria of a pair from its two directions' results (hist, hist2 are consumed).
extern "C" int rubik_medians_f32(const uint32_t* rk, const uint32_t* ak, int64_t n, const uint32_t* rk2,
                                 const uint32_t* ak2, int64_t n2, int32_t* hist, const int32_t* hist2,
                                 double* scale, double* angle) {
  return medians_f32(rk, ak, n, rk2, ak2, n2, hist, hist2, scale, angle);
}
extern "C" int64_t rubik_hist_size() { return HIST_SIZE; }
#endif
#if RUBIK_AVX512
RUBIK_EXPORT_DIRECTION(rubik_direction_f32_avx512, 512)
#endif

// The kernel behind rubik_pair_criteria_f32: 512 (AVX-512), 2 (AVX2) or 0 (portable C++).
extern "C" int rubik_native_isa() { return RUBIK_AVX512 ? 512 : (RUBIK_AVX2 ? 2 : 0); }

extern "C" int rubik_native_abi_version() { return 2; }
