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

#include "threads.h"

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr double C0 = 0.28209479177387814;
constexpr double C1 = 0.4886025119029199;
constexpr double C2[5] = {1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
                          0.5462742152960396};
constexpr double C3[7] = {-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154,
                          -0.4570457994644658, 1.445305721320277, -0.5900435899266435};

using econsg::parallel_chunks;

// basis Y[0..K) at the unit direction (x, y, z); with dY, also its derivatives dY[k][0..3)
template <typename T>
inline void basis(int degree, T x, T y, T z, T* Y, T (*dY)[3]) {
  Y[0] = T(C0);
  if (dY) dY[0][0] = dY[0][1] = dY[0][2] = 0;
  if (degree < 1) return;
  Y[1] = T(-C1) * y; Y[2] = T(C1) * z; Y[3] = T(-C1) * x;
  if (dY) {
    dY[1][0] = 0; dY[1][1] = T(-C1); dY[1][2] = 0;
    dY[2][0] = 0; dY[2][1] = 0; dY[2][2] = T(C1);
    dY[3][0] = T(-C1); dY[3][1] = 0; dY[3][2] = 0;
  }
  if (degree < 2) return;
  const T xx = x * x, yy = y * y, zz = z * z, xy = x * y, yz = y * z, xz = x * z;
  Y[4] = T(C2[0]) * xy;
  Y[5] = T(C2[1]) * yz;
  Y[6] = T(C2[2]) * (T(2) * zz - xx - yy);
  Y[7] = T(C2[3]) * xz;
  Y[8] = T(C2[4]) * (xx - yy);
  if (dY) {
    dY[4][0] = T(C2[0]) * y; dY[4][1] = T(C2[0]) * x; dY[4][2] = 0;
    dY[5][0] = 0; dY[5][1] = T(C2[1]) * z; dY[5][2] = T(C2[1]) * y;
    dY[6][0] = T(C2[2]) * T(-2) * x; dY[6][1] = T(C2[2]) * T(-2) * y; dY[6][2] = T(C2[2]) * T(4) * z;
    dY[7][0] = T(C2[3]) * z; dY[7][1] = 0; dY[7][2] = T(C2[3]) * x;
    dY[8][0] = T(C2[4]) * T(2) * x; dY[8][1] = T(C2[4]) * T(-2) * y; dY[8][2] = 0;
  }
  if (degree < 3) return;
  Y[9] = T(C3[0]) * y * (T(3) * xx - yy);
  Y[10] = T(C3[1]) * xy * z;
  Y[11] = T(C3[2]) * y * (T(4) * zz - xx - yy);
  Y[12] = T(C3[3]) * z * (T(2) * zz - T(3) * xx - T(3) * yy);
  Y[13] = T(C3[4]) * x * (T(4) * zz - xx - yy);
  Y[14] = T(C3[5]) * z * (xx - yy);
  Y[15] = T(C3[6]) * x * (xx - T(3) * yy);
  if (dY) {
    dY[9][0] = T(C3[0]) * T(6) * xy; dY[9][1] = T(C3[0]) * (T(3) * xx - T(3) * yy); dY[9][2] = 0;
    dY[10][0] = T(C3[1]) * yz; dY[10][1] = T(C3[1]) * xz; dY[10][2] = T(C3[1]) * xy;
    dY[11][0] = T(C3[2]) * T(-2) * xy; dY[11][1] = T(C3[2]) * (T(4) * zz - xx - T(3) * yy);
    dY[11][2] = T(C3[2]) * T(8) * yz;
    dY[12][0] = T(C3[3]) * T(-6) * xz; dY[12][1] = T(C3[3]) * T(-6) * yz;
    dY[12][2] = T(C3[3]) * (T(6) * zz - T(3) * xx - T(3) * yy);
    dY[13][0] = T(C3[4]) * (T(4) * zz - T(3) * xx - yy); dY[13][1] = T(C3[4]) * T(-2) * xy;
    dY[13][2] = T(C3[4]) * T(8) * xz;
    dY[14][0] = T(C3[5]) * T(2) * xz; dY[14][1] = T(C3[5]) * T(-2) * yz; dY[14][2] = T(C3[5]) * (xx - yy);
    dY[15][0] = T(C3[6]) * (T(3) * xx - T(3) * yy); dY[15][1] = T(C3[6]) * T(-6) * xy; dY[15][2] = 0;
  }
}

template <typename T>
inline void direction(const T* mean, const T* campos, T* dir, T& norm) {
  const T d0 = mean[0] - campos[0], d1 = mean[1] - campos[1], d2 = mean[2] - campos[2];
  norm = std::max(std::sqrt(d0 * d0 + d1 * d1 + d2 * d2), T(1e-12));  // F.normalize's eps
  dir[0] = d0 / norm;
  dir[1] = d1 / norm;
  dir[2] = d2 / norm;
}

template <typename T>
void forward_impl(int degree, const T* means, const T* campos, const T* dc, const T* rest, int64_t N, int C,
                  int Krest, T* out) {
  const int K = (degree + 1) * (degree + 1);
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    T Y[16], dir[3], norm;
    for (int64_t i = lo; i < hi; ++i) {
      direction(means + 3 * i, campos, dir, norm);
      basis<T>(degree, dir[0], dir[1], dir[2], Y, nullptr);
      const T* r = rest + i * Krest * C;
      for (int c = 0; c < C; ++c) {
        T v = T(C0) * dc[i * C + c];
        for (int k = 1; k < K; ++k) v += Y[k] * r[(k - 1) * C + c];
        v += T(0.5);
        out[i * C + c] = v > T(0) ? v : T(0);
      }
    }
  });
}

template <typename T>
void backward_impl(int degree, const T* means, const T* campos, const T* dc, const T* rest, int64_t N, int C,
                   int Krest, const T* g_out, T* g_means, T* g_dc, T* g_rest) {
  const int K = (degree + 1) * (degree + 1);
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    T Y[16], dY[16][3], dir[3], norm, g[64];
    for (int64_t i = lo; i < hi; ++i) {
      direction(means + 3 * i, campos, dir, norm);
      basis<T>(degree, dir[0], dir[1], dir[2], Y, dY);
      const T* r = rest + i * Krest * C;
      T* gr = g_rest + i * Krest * C;
      for (int c = 0; c < C; ++c) {  // the clamp at 0 passes the gradient where the value is positive
        T v = T(C0) * dc[i * C + c];
        for (int k = 1; k < K; ++k) v += Y[k] * r[(k - 1) * C + c];
        g[c] = v + T(0.5) > T(0) ? g_out[i * C + c] : T(0);
        g_dc[i * C + c] = T(C0) * g[c];
      }
      for (int k = 1; k < Krest + 1; ++k)
        for (int c = 0; c < C; ++c) gr[(k - 1) * C + c] = k < K ? Y[k] * g[c] : T(0);
      T gdir[3] = {0, 0, 0};
      for (int k = 1; k < K; ++k) {
        T gY = 0;
        for (int c = 0; c < C; ++c) gY += r[(k - 1) * C + c] * g[c];
        gdir[0] += gY * dY[k][0];
        gdir[1] += gY * dY[k][1];
        gdir[2] += gY * dY[k][2];
      }
      const T dot = gdir[0] * dir[0] + gdir[1] * dir[1] + gdir[2] * dir[2];
      for (int j = 0; j < 3; ++j) g_means[3 * i + j] = (gdir[j] - dir[j] * dot) / norm;
    }
  });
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
    forward_impl<scalar_t>(int(degree), means.data_ptr<scalar_t>(), campos.data_ptr<scalar_t>(), dc.data_ptr<scalar_t>(),
                           rest.data_ptr<scalar_t>(), N, C, Krest, out.data_ptr<scalar_t>());
  });
  return out;
}

std::vector<at::Tensor> sh_backward(int64_t degree, at::Tensor means, at::Tensor campos, at::Tensor dc,
                                    at::Tensor rest, at::Tensor g_out) {
  const int64_t N = means.size(0);
  const int C = int(dc.size(2)), Krest = int(rest.size(1));
  auto g = g_out.to(means.scalar_type()).contiguous();
  auto g_means = at::empty_like(means), g_dc = at::empty_like(dc), g_rest = at::empty_like(rest);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "sh_backward", [&] {
    backward_impl<scalar_t>(int(degree), means.data_ptr<scalar_t>(), campos.data_ptr<scalar_t>(), dc.data_ptr<scalar_t>(),
                            rest.data_ptr<scalar_t>(), N, C, Krest, g.data_ptr<scalar_t>(), g_means.data_ptr<scalar_t>(),
                            g_dc.data_ptr<scalar_t>(), g_rest.data_ptr<scalar_t>());
  });
  return {g_means, g_dc, g_rest};
}

TORCH_LIBRARY(econsg_sh, m) {
  m.def("forward", &sh_forward);
  m.def("backward", &sh_backward);
}
