// View-dependent colour from spherical harmonics (gaussians/sh.py), forward and exact backward.
//
// colour_c = max(0, C0 dc_c + sum_{k>=1} Y_k(d) rest_{k-1,c} + 0.5), d the unit direction from the
// camera centre to the Gaussian; the same basis and constants as gaussians/sh.py (the 3DGS
// reference). The backward returns the gradient of the DC and higher coefficients and of the
// means (through the direction), as autograd of the PyTorch version does; the camera centre is
// a constant. Registered as torch.ops.econsg_sh.{forward,backward}.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "simd.h"
#include "threads.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <type_traits>
#include <vector>

#if defined(__AVX__)
#include <immintrin.h>
#endif

namespace {

constexpr double C0 = 0.28209479177387814;
constexpr double C1 = 0.4886025119029199;
constexpr double C2[5] = {1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
                          0.5462742152960396};
constexpr double C3[7] = {-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
                          -0.4570457994644658, 1.445305721320277, -0.5900435899266435};

using econsg::parallel_chunks;
using econsg::Lanes;
using econsg::LANE_BYTES;
using econsg::rounded;

// Gaussians go through the direction and the basis (and its derivatives) in batches of one vector
// register of lanes (AVX-512: 16 float, 8 double; AVX2: 8, 4), each lane the same operations, in
// the same order and with the same roundings, as the per-Gaussian scalar code this replaced as
// built here (-march=native, AVX-512), so the results are the same bit for bit (checked against
// that kernel on float32 and float64, degrees 0-3). Built for another target, that kernel's
// compiler fused other products, so there the last bits may differ from its results.
// The coefficient sums then run per Gaussian over a basis read back from the batch, fully
// unrolled for the degree and (for C = 3, the colour model) the channel count.

// sqrt lane by lane: one AVX-512 instruction, two AVX ones on 256-bit halves, else per lane
template <typename V>
inline V vsqrt(V a) {
#if defined(__AVX512F__)
  if constexpr (sizeof(a[0]) == 4) return (V)_mm512_sqrt_ps((__m512)a);
  else return (V)_mm512_sqrt_pd((__m512d)a);
#elif defined(__AVX__)
  for (size_t h = 0; h < sizeof(V); h += 32) {
    char* p = reinterpret_cast<char*>(&a) + h;
    if constexpr (sizeof(a[0]) == 4)
      _mm256_storeu_ps(reinterpret_cast<float*>(p), _mm256_sqrt_ps(_mm256_loadu_ps(reinterpret_cast<float*>(p))));
    else
      _mm256_storeu_pd(reinterpret_cast<double*>(p), _mm256_sqrt_pd(_mm256_loadu_pd(reinterpret_cast<double*>(p))));
  }
  return a;
#else
  for (int l = 0; l < int(sizeof(V) / sizeof(a[0])); ++l) a[l] = std::sqrt(a[l]);
  return a;
#endif
}

// rounded() (simd.h) marks a product that stays rounded. The scalar kernel this replaced looped
// over run-time degree and channel counts, so its running sums began from a rounded product (C0 dc,
// or 0) and fused only the products inside the loop; the unrolled loops here put the same barrier
// where the loop's boundary was.

// a * b + c with one rounding, lane by lane
template <typename S>
inline S fmadd(S a, S b, S c) {
#if defined(__AVX512F__)
  if constexpr (sizeof(a[0]) == 4) return (S)_mm512_fmadd_ps((__m512)a, (__m512)b, (__m512)c);
  else return (S)_mm512_fmadd_pd((__m512d)a, (__m512d)b, (__m512d)c);
#elif defined(__FMA__)
  for (size_t h = 0; h < sizeof(S); h += 32) {  // 256-bit halves
    if constexpr (sizeof(a[0]) == 4) {
      float *pa = reinterpret_cast<float*>(reinterpret_cast<char*>(&a) + h),
            *pb = reinterpret_cast<float*>(reinterpret_cast<char*>(&b) + h),
            *pc = reinterpret_cast<float*>(reinterpret_cast<char*>(&c) + h);
      _mm256_storeu_ps(pa, _mm256_fmadd_ps(_mm256_loadu_ps(pa), _mm256_loadu_ps(pb), _mm256_loadu_ps(pc)));
    } else {
      double *pa = reinterpret_cast<double*>(reinterpret_cast<char*>(&a) + h),
             *pb = reinterpret_cast<double*>(reinterpret_cast<char*>(&b) + h),
             *pc = reinterpret_cast<double*>(reinterpret_cast<char*>(&c) + h);
      _mm256_storeu_pd(pa, _mm256_fmadd_pd(_mm256_loadu_pd(pa), _mm256_loadu_pd(pb), _mm256_loadu_pd(pc)));
    }
  }
  return a;
#else
  for (int l = 0; l < int(sizeof(S) / sizeof(a[0])); ++l) a[l] = std::fma(a[l], b[l], c[l]);
  return a;
#endif
}

// basis Y[0..K) at the unit direction (x, y, z) and, with dY, its derivatives dY[k][0..3); S is a
// lane vector, T its element type. Every rounding is that of the scalar kernel this replaced: its
// compiler saw the bands as separate blocks (the degree was a run-time value), so it fused no
// product of one band into a sum of another; the unrolled code here marks those products rounded,
// and spells out the fusions that kernel made inside band 3.
template <typename T, typename S>
inline void basis(int degree, S x, S y, S z, S* Y, S (*dY)[3]) {
  const S zero = S{} + T(0);
  Y[0] = zero + T(C0);
  if (dY) dY[0][0] = dY[0][1] = dY[0][2] = zero;
  if (degree < 1) return;
  Y[1] = T(-C1) * y; Y[2] = T(C1) * z; Y[3] = T(-C1) * x;
  if (dY) {
    dY[1][0] = zero; dY[1][1] = zero + T(-C1); dY[1][2] = zero;
    dY[2][0] = zero; dY[2][1] = zero; dY[2][2] = zero + T(C1);
    dY[3][0] = zero + T(-C1); dY[3][1] = zero; dY[3][2] = zero;
  }
  if (degree < 2) return;
  // rounded: in the scalar kernel their other uses lay in the degree-3 block, so none was fused
  const S xx = rounded(x * x), yy = rounded(y * y), zz = rounded(z * z), xy = rounded(x * y), yz = rounded(y * z),
          xz = rounded(x * z);
  Y[4] = T(C2[0]) * xy;
  Y[5] = T(C2[1]) * yz;
  Y[6] = T(C2[2]) * (T(2) * zz - xx - yy);
  Y[7] = T(C2[3]) * xz;
  Y[8] = T(C2[4]) * (xx - yy);
  if (dY) {
    dY[4][0] = T(C2[0]) * y; dY[4][1] = T(C2[0]) * x; dY[4][2] = zero;
    dY[5][0] = zero; dY[5][1] = T(C2[1]) * z; dY[5][2] = T(C2[1]) * y;
    dY[6][0] = T(C2[2]) * T(-2) * x; dY[6][1] = T(C2[2]) * T(-2) * y; dY[6][2] = T(C2[2]) * T(4) * z;
    dY[7][0] = T(C2[3]) * z; dY[7][1] = zero; dY[7][2] = T(C2[3]) * x;
    dY[8][0] = T(C2[4]) * T(2) * x; dY[8][1] = T(C2[4]) * T(-2) * y; dY[8][2] = zero;
  }
  if (degree < 3) return;
  // The band-3 products 3 xx, 4 zz, 3 yy, 6 zz: the scalar kernel's compiler fused a product into
  // each of its sums where it could (in statement order), which differs between the forward and
  // the backward (where the derivatives use them too); spelt out here, fused or rounded as it was.
  const S c3 = zero + T(3), c4 = zero + T(4);
  // band 3 from its inner factors (3 xx - yy, 4 zz - xx - yy, 2 zz - 3 xx - 3 yy, xx - 3 yy),
  // which the forward and the backward round differently
  auto band3 = [&](const S& i9, const S& i11, const S& i12, const S& i15) {
    Y[9] = T(C3[0]) * y * i9;
    Y[10] = T(C3[1]) * xy * z;
    Y[11] = T(C3[2]) * y * i11;
    Y[12] = T(C3[3]) * z * i12;
    Y[13] = T(C3[4]) * x * i11;
    Y[14] = T(C3[5]) * z * (xx - yy);
    Y[15] = T(C3[6]) * x * i15;
  };
  if (!dY) {
    band3(fmadd(c3, xx, -yy), fmadd(c4, zz, -xx) - yy, fmadd(-c3, yy, fmadd(-c3, xx, zz + zz)),
          fmadd(-c3, yy, xx));
    return;
  }
  const S yy3 = rounded(T(3) * yy), zz4 = rounded(T(4) * zz), zz6 = rounded(T(6) * zz);
  band3(fmadd(c3, xx, -yy), (zz4 - xx) - yy, fmadd(-c3, xx, zz + zz) - yy3, xx - yy3);
  const S d3 = fmadd(c3, xx, -yy3);  // 3 xx - 3 yy
  {
    dY[9][0] = T(C3[0]) * T(6) * xy; dY[9][1] = T(C3[0]) * d3; dY[9][2] = zero;
    dY[10][0] = T(C3[1]) * yz; dY[10][1] = T(C3[1]) * xz; dY[10][2] = T(C3[1]) * xy;
    dY[11][0] = T(C3[2]) * T(-2) * xy; dY[11][1] = T(C3[2]) * ((zz4 - xx) - yy3);
    dY[11][2] = T(C3[2]) * T(8) * yz;
    dY[12][0] = T(C3[3]) * T(-6) * xz; dY[12][1] = T(C3[3]) * T(-6) * yz;
    dY[12][2] = T(C3[3]) * (fmadd(-c3, xx, zz6) - yy3);
    dY[13][0] = T(C3[4]) * (fmadd(-c3, xx, zz4) - yy); dY[13][1] = T(C3[4]) * T(-2) * xy;
    dY[13][2] = T(C3[4]) * T(8) * xz;
    dY[14][0] = T(C3[5]) * T(2) * xz; dY[14][1] = T(C3[5]) * T(-2) * yz; dY[14][2] = T(C3[5]) * (xx - yy);
    dY[15][0] = T(C3[6]) * d3; dY[15][1] = T(C3[6]) * T(-6) * xy; dY[15][2] = zero;
  }
}

// the unit directions of lanes [i0, i0 + n) (n <= NL; the lanes past n repeat the last Gaussian)
template <typename T>
inline void directions(const T* means, const T* campos, int64_t i0, int n, typename Lanes<T>::V* dir,
                       typename Lanes<T>::V& norm) {
  typedef typename Lanes<T>::V V;
  constexpr int NL = Lanes<T>::N;
  T m[3][NL];
  for (int l = 0; l < NL; ++l) {
    const T* p = means + 3 * (i0 + std::min(l, n - 1));
    m[0][l] = p[0];
    m[1][l] = p[1];
    m[2][l] = p[2];
  }
  V d[3];
  for (int j = 0; j < 3; ++j) {
    std::memcpy(&d[j], m[j], sizeof(V));
    d[j] = d[j] - campos[j];
  }
  const V s = vsqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]);
  norm = s < T(1e-12) ? V{} + T(1e-12) : s;  // std::max(s, 1e-12): F.normalize's eps
  for (int j = 0; j < 3; ++j) dir[j] = d[j] / norm;
}

// CC = 0: the channel count C at run time (at most 64), else C == CC
template <int DEGREE, int CC, typename T>
void forward_impl(const T* means, const T* campos, const T* dc, const T* rest, int64_t N, int Cr, int Krest,
                  T* out) {
  typedef typename Lanes<T>::V V;
  constexpr int NL = Lanes<T>::N, K = (DEGREE + 1) * (DEGREE + 1);
  const int C = CC ? CC : Cr;
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    V dir[3], norm, Yv[16];
    T Y[K][NL];
    for (int64_t i0 = lo; i0 < hi; i0 += NL) {
      const int n = int(std::min<int64_t>(NL, hi - i0));
      directions(means, campos, i0, n, dir, norm);
      basis<T, V>(DEGREE, dir[0], dir[1], dir[2], Yv, nullptr);
      std::memcpy(Y, Yv, sizeof(Y));
      for (int l = 0; l < n; ++l) {
        const int64_t i = i0 + l;
        const T* r = rest + i * Krest * C;
        for (int c = 0; c < C; ++c) {
          T v = rounded(T(C0) * dc[i * C + c]);
          for (int k = 1; k < K; ++k) v += Y[k][l] * r[(k - 1) * C + c];
          v = rounded(v) + T(0.5);
          out[i * C + c] = v > T(0) ? v : T(0);
        }
      }
    }
  });
}

template <int DEGREE, int CC, typename T>
void backward_impl(const T* means, const T* campos, const T* dc, const T* rest, int64_t N, int Cr, int Krest,
                   const T* g_out, const T* colours, T* g_means, T* g_dc, T* g_rest) {
  typedef typename Lanes<T>::V V;
  constexpr int NL = Lanes<T>::N, K = (DEGREE + 1) * (DEGREE + 1);
  const int C = CC ? CC : Cr;
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    V dir[3], norm, Yv[16], dY[16][3], gYv[K];
    T Y[K][NL], gY[K][NL], g[CC ? CC : 64];
    for (int64_t i0 = lo; i0 < hi; i0 += NL) {
      const int n = int(std::min<int64_t>(NL, hi - i0));
      directions(means, campos, i0, n, dir, norm);
      basis<T, V>(DEGREE, dir[0], dir[1], dir[2], Yv, dY);
      std::memcpy(Y, Yv, sizeof(Y));
      for (int l = 0; l < NL; ++l) {
        const int64_t i = i0 + std::min(l, n - 1);  // lanes past n: a copy, never stored
        const T* r = rest + i * Krest * C;
        T* gr = g_rest + i * Krest * C;
        // the clamp at 0 passes the gradient where the value is positive: read off the forward's
        // colours where given (positive exactly where the value was), else recomputed
        if (colours) {
          for (int c = 0; c < C; ++c) g[c] = colours[i * C + c] > T(0) ? g_out[i * C + c] : T(0);
        } else {
          for (int c = 0; c < C; ++c) {
            T v = rounded(T(C0) * dc[i * C + c]);
            for (int k = 1; k < K; ++k) v += Y[k][l] * r[(k - 1) * C + c];
            g[c] = rounded(v) + T(0.5) > T(0) ? g_out[i * C + c] : T(0);
          }
        }
        if (l < n)
          for (int c = 0; c < C; ++c) g_dc[i * C + c] = T(C0) * g[c];
        if (l < n) {
          for (int k = 1; k < K; ++k)
            for (int c = 0; c < C; ++c) gr[(k - 1) * C + c] = Y[k][l] * g[c];
          for (int k = K; k < Krest + 1; ++k)
            for (int c = 0; c < C; ++c) gr[(k - 1) * C + c] = T(0);
        }
        for (int k = 1; k < K; ++k) {
          T s = 0;
          for (int c = 0; c < C; ++c) s += r[(k - 1) * C + c] * g[c];
          gY[k][l] = s;
        }
      }
      std::memcpy(gYv, gY, sizeof(gY));
      V gdir[3] = {V{}, V{}, V{}};
      for (int k = 1; k < K; ++k) {
        gdir[0] += gYv[k] * dY[k][0];
        gdir[1] += gYv[k] * dY[k][1];
        gdir[2] += gYv[k] * dY[k][2];
      }
      const V dot = gdir[0] * dir[0] + gdir[1] * dir[1] + gdir[2] * dir[2];
      V gm[3];
      for (int j = 0; j < 3; ++j) gm[j] = (gdir[j] - dir[j] * dot) / norm;
      for (int l = 0; l < n; ++l)
        for (int j = 0; j < 3; ++j) g_means[3 * (i0 + l) + j] = gm[j][l];
    }
  });
}

// the kernel for (degree, C): compiled for every degree, with C = 3 unrolled and any other C at run time
template <typename T, typename F>
void dispatch(int degree, int C, F&& f) {
  auto with_c = [&](auto deg) {
    if (C == 3) f(deg, std::integral_constant<int, 3>{});
    else f(deg, std::integral_constant<int, 0>{});
  };
  switch (degree) {
    case 0: with_c(std::integral_constant<int, 0>{}); break;
    case 1: with_c(std::integral_constant<int, 1>{}); break;
    case 2: with_c(std::integral_constant<int, 2>{}); break;
    default: with_c(std::integral_constant<int, 3>{}); break;
  }
}

}  // namespace

at::Tensor sh_forward(int64_t degree, at::Tensor means, at::Tensor campos, at::Tensor dc, at::Tensor rest) {
  TORCH_CHECK(degree >= 0 && degree <= 3, "sh ext: degree must be 0..3");
  for (auto* t : {&means, &campos, &dc, &rest}) {
    TORCH_CHECK(!t->is_cuda() && t->is_contiguous(), "sh ext: inputs must be contiguous CPU tensors");
    TORCH_CHECK(t->scalar_type() == means.scalar_type(), "sh ext: inputs must share a dtype");
  }
  const int64_t N = means.size(0);
  const int C = int(dc.size(2)), Krest = int(rest.size(1));
  TORCH_CHECK(C <= 64, "sh ext: at most 64 channels");
  TORCH_CHECK((degree + 1) * (degree + 1) <= Krest + 1, "sh ext: too few coefficients for the degree");
  auto out = at::empty({N, C}, means.options());
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "sh_forward", [&] {
    dispatch<scalar_t>(int(degree), C, [&](auto deg, auto cc) {
      forward_impl<decltype(deg)::value, decltype(cc)::value, scalar_t>(
          means.data_ptr<scalar_t>(), campos.data_ptr<scalar_t>(), dc.data_ptr<scalar_t>(),
          rest.data_ptr<scalar_t>(), N, C, Krest, out.data_ptr<scalar_t>());
    });
  });
  return out;
}

std::vector<at::Tensor> sh_backward(int64_t degree, at::Tensor means, at::Tensor campos, at::Tensor dc,
                                    at::Tensor rest, at::Tensor g_out, const c10::optional<at::Tensor>& colours) {
  const int64_t N = means.size(0);
  const int C = int(dc.size(2)), Krest = int(rest.size(1));
  auto g = g_out.to(means.scalar_type()).contiguous();
  at::Tensor col;
  if (colours.has_value() && colours->defined()) {
    col = colours->contiguous();
    TORCH_CHECK(col.scalar_type() == means.scalar_type() && col.numel() == N * C,
                "sh ext: colours must be the forward's [N, C] output");
  }
  auto g_means = at::empty_like(means), g_dc = at::empty_like(dc), g_rest = at::empty_like(rest);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "sh_backward", [&] {
    dispatch<scalar_t>(int(degree), C, [&](auto deg, auto cc) {
      backward_impl<decltype(deg)::value, decltype(cc)::value, scalar_t>(
          means.data_ptr<scalar_t>(), campos.data_ptr<scalar_t>(), dc.data_ptr<scalar_t>(),
          rest.data_ptr<scalar_t>(), N, C, Krest, g.data_ptr<scalar_t>(),
          col.defined() ? col.data_ptr<scalar_t>() : nullptr, g_means.data_ptr<scalar_t>(), g_dc.data_ptr<scalar_t>(),
          g_rest.data_ptr<scalar_t>());
    });
  });
  return {g_means, g_dc, g_rest};
}

TORCH_LIBRARY(econsg_sh, m) {
  m.def("forward", &sh_forward);
  // colours: the forward's output, which gives the clamp without recomputing the sums (None: recompute)
  m.def("backward(int degree, Tensor means, Tensor campos, Tensor dc, Tensor rest, Tensor g_out, "
        "Tensor? colours=None) -> Tensor[]",
        &sh_backward);
}
