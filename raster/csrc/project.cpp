// EWA projection of 3D Gaussians (raster/project.py), forward and exact backward, per Gaussian.
//
// The same arithmetic as `project_torch` in raster/project.py, written out per Gaussian so one
// pass replaces the ~150 small tensor operations (and their autograd nodes) of the PyTorch
// version. The camera (viewmat, K) is a constant: no gradient flows to it. A culled Gaussian
// (behind the near plane, or with a degenerate 2D covariance) gets the placeholder values of the
// PyTorch version and a zero gradient: the rasteriser never reads it.
//
// Registered as torch.ops.econsg_project.{forward,backward}.
#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include "threads.h"

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int TILE = 16;
constexpr double EPS2D = 0.3;  // raster/project.py EPS2D

using econsg::parallel_chunks;

struct Camera {
  double R[3][3], t[3], fx, fy, cx, cy, lim_x_pos, lim_x_neg, lim_y_pos, lim_y_neg, near;
  int W, H;
};

Camera make_camera(const at::Tensor& viewmat, const at::Tensor& K, int64_t W, int64_t H, double near) {
  auto vm = viewmat.to(at::kDouble).contiguous();
  auto k = K.to(at::kDouble).contiguous();
  const double* v = vm.data_ptr<double>();
  const double* kk = k.data_ptr<double>();
  Camera c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[i][j] = v[4 * i + j];
    c.t[i] = v[4 * i + 3];
  }
  c.fx = kk[0];
  c.fy = kk[4];
  c.cx = kk[2];
  c.cy = kk[5];
  const double tan_fovx = 0.5 * double(W) / c.fx, tan_fovy = 0.5 * double(H) / c.fy;
  c.lim_x_pos = (double(W) - c.cx) / c.fx + 0.3 * tan_fovx;
  c.lim_x_neg = c.cx / c.fx + 0.3 * tan_fovx;
  c.lim_y_pos = (double(H) - c.cy) / c.fy + 0.3 * tan_fovy;
  c.lim_y_neg = c.cy / c.fy + 0.3 * tan_fovy;
  c.near = near;
  c.W = int(W);
  c.H = int(H);
  return c;
}

// Everything the backward needs of one Gaussian, recomputed from the inputs (cheaper than storing).
template <typename T>
struct Local {
  T x, y, z, inv_z, tx, ty, jx, jx_z, jy, jy_z;
  bool clamp_x, clamp_y, valid;
  T qn[4], qnorm, r[3][3], jw0[3], jw1[3], m0[3], m1[3], u0[3], u1[3], a, b, c, det;
};

template <typename T>
inline void compute_local(const Camera& cam, const T* mean, const T* quat, const T* scale, Local<T>& L) {
  const T m[3] = {mean[0], mean[1], mean[2]};
  T p[3];
  for (int i = 0; i < 3; ++i) p[i] = T(cam.R[i][0]) * m[0] + T(cam.R[i][1]) * m[1] + T(cam.R[i][2]) * m[2] + T(cam.t[i]);
  L.x = p[0];
  L.y = p[1];
  L.z = p[2];
  L.valid = L.z > T(cam.near);
  const T zs = L.valid ? L.z : T(1);
  L.inv_z = T(1) / zs;
  const T xz = L.x / zs, yz = L.y / zs;
  const T cxv = std::min(std::max(xz, T(-cam.lim_x_neg)), T(cam.lim_x_pos));
  const T cyv = std::min(std::max(yz, T(-cam.lim_y_neg)), T(cam.lim_y_pos));
  L.clamp_x = cxv != xz;
  L.clamp_y = cyv != yz;
  L.tx = zs * cxv;
  L.ty = zs * cyv;
  const T fx = T(cam.fx), fy = T(cam.fy);
  L.jx = fx * L.inv_z;
  L.jx_z = fx * L.tx * L.inv_z * L.inv_z;
  L.jy = fy * L.inv_z;
  L.jy_z = fy * L.ty * L.inv_z * L.inv_z;
  for (int k = 0; k < 3; ++k) {
    L.jw0[k] = L.jx * T(cam.R[0][k]) - L.jx_z * T(cam.R[2][k]);
    L.jw1[k] = L.jy * T(cam.R[1][k]) - L.jy_z * T(cam.R[2][k]);
  }
  L.qnorm = std::sqrt(quat[0] * quat[0] + quat[1] * quat[1] + quat[2] * quat[2] + quat[3] * quat[3]);
  for (int i = 0; i < 4; ++i) L.qn[i] = quat[i] / L.qnorm;
  const T w = L.qn[0], x = L.qn[1], y = L.qn[2], z = L.qn[3];
  const T xx = x * x, yy = y * y, zz = z * z, xy = x * y, xz2 = x * z, yz2 = y * z, wx = w * x, wy = w * y, wz = w * z;
  L.r[0][0] = 1 - 2 * (yy + zz); L.r[0][1] = 2 * (xy - wz); L.r[0][2] = 2 * (xz2 + wy);
  L.r[1][0] = 2 * (xy + wz); L.r[1][1] = 1 - 2 * (xx + zz); L.r[1][2] = 2 * (yz2 - wx);
  L.r[2][0] = 2 * (xz2 - wy); L.r[2][1] = 2 * (yz2 + wx); L.r[2][2] = 1 - 2 * (xx + yy);
  for (int j = 0; j < 3; ++j) {
    L.m0[j] = L.jw0[0] * L.r[0][j] + L.jw0[1] * L.r[1][j] + L.jw0[2] * L.r[2][j];
    L.m1[j] = L.jw1[0] * L.r[0][j] + L.jw1[1] * L.r[1][j] + L.jw1[2] * L.r[2][j];
    L.u0[j] = scale[j] * L.m0[j];
    L.u1[j] = scale[j] * L.m1[j];
  }
  L.a = L.u0[0] * L.u0[0] + L.u0[1] * L.u0[1] + L.u0[2] * L.u0[2] + T(EPS2D);
  L.b = L.u0[0] * L.u1[0] + L.u0[1] * L.u1[1] + L.u0[2] * L.u1[2];
  L.c = L.u1[0] * L.u1[0] + L.u1[1] * L.u1[1] + L.u1[2] * L.u1[2] + T(EPS2D);
  L.det = L.a * L.c - L.b * L.b;
  L.valid = L.valid && L.det > 0;
}

template <typename T>
void forward_impl(const Camera& cam, const T* means, const T* quats, const T* scales, int64_t N, T* means2d,
                  T* conics, T* depths, int32_t* radii, int32_t* rect) {
  const int n_tx = (cam.W + TILE - 1) / TILE, n_ty = (cam.H + TILE - 1) / TILE;
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    Local<T> L;
    for (int64_t i = lo; i < hi; ++i) {
      compute_local(cam, means + 3 * i, quats + 4 * i, scales + 3 * i, L);
      const T zs = L.z > T(cam.near) ? L.z : T(1);
      const T u = T(cam.fx) * L.x / zs + T(cam.cx), v = T(cam.fy) * L.y / zs + T(cam.cy);
      means2d[2 * i] = u;
      means2d[2 * i + 1] = v;
      depths[i] = L.z;
      const T ds = L.valid ? L.det : T(1);
      conics[3 * i] = L.c / ds;
      conics[3 * i + 1] = -L.b / ds;
      conics[3 * i + 2] = L.a / ds;
      T radius = 0;
      if (L.valid) {
        const T mid = T(0.5) * (L.a + L.c);
        const T lam = mid + std::sqrt(std::max(mid * mid - L.det, T(0.1)));
        radius = std::ceil(T(3) * std::sqrt(std::max(lam, T(0))));
      }
      const bool on_screen = (u + radius >= 0) && (u - radius <= T(cam.W - 1)) && (v + radius >= 0) &&
                             (v - radius <= T(cam.H - 1));
      if (!(on_screen && radius > 0)) radius = 0;
      auto clampt = [](T val, int hi_) { return std::min(std::max(val, T(0)), T(hi_)); };
      rect[4 * i] = int32_t(clampt(std::ceil((u - radius - T(TILE - 1)) / T(TILE)), n_tx - 1));
      rect[4 * i + 1] = int32_t(clampt(std::floor((u + radius) / T(TILE)), n_tx - 1));
      rect[4 * i + 2] = int32_t(clampt(std::ceil((v - radius - T(TILE - 1)) / T(TILE)), n_ty - 1));
      rect[4 * i + 3] = int32_t(clampt(std::floor((v + radius) / T(TILE)), n_ty - 1));
      radii[i] = int32_t(radius);
    }
  });
}

template <typename T>
void backward_impl(const Camera& cam, const T* means, const T* quats, const T* scales, int64_t N,
                   const T* g_means2d, const T* g_conics, const T* g_depths, T* g_means, T* g_quats, T* g_scales) {
  parallel_chunks(N, [&](int64_t lo, int64_t hi) {
    Local<T> L;
    for (int64_t i = lo; i < hi; ++i) {
      T* gm = g_means + 3 * i;
      T* gq = g_quats + 4 * i;
      T* gs = g_scales + 3 * i;
      compute_local(cam, means + 3 * i, quats + 4 * i, scales + 3 * i, L);
      if (!L.valid) {
        gm[0] = gm[1] = gm[2] = 0;
        gq[0] = gq[1] = gq[2] = gq[3] = 0;
        gs[0] = gs[1] = gs[2] = 0;
        continue;
      }
      const T gu = g_means2d[2 * i], gv = g_means2d[2 * i + 1];
      const T gc0 = g_conics[3 * i], gc1 = g_conics[3 * i + 1], gc2 = g_conics[3 * i + 2];
      // conic = (c, -b, a) / det, det = a c - b^2
      const T id = T(1) / L.det, id2 = id * id;
      const T a = L.a, b = L.b, c = L.c;
      const T ga = gc0 * (-c * c * id2) + gc1 * (b * c * id2) + gc2 * (id - a * c * id2);
      const T gb = gc0 * (2 * b * c * id2) + gc1 * (-id - 2 * b * b * id2) + gc2 * (2 * a * b * id2);
      const T gcc = gc0 * (id - c * a * id2) + gc1 * (b * a * id2) + gc2 * (-a * a * id2);
      T gM0[3], gM1[3];
      for (int j = 0; j < 3; ++j) {
        const T gu0 = 2 * ga * L.u0[j] + gb * L.u1[j];
        const T gu1 = gb * L.u0[j] + 2 * gcc * L.u1[j];
        gs[j] = gu0 * L.m0[j] + gu1 * L.m1[j];
        gM0[j] = gu0 * scales[3 * i + j];
        gM1[j] = gu1 * scales[3 * i + j];
      }
      T G[3][3], gjw0[3], gjw1[3];
      for (int k = 0; k < 3; ++k) {
        gjw0[k] = gM0[0] * L.r[k][0] + gM0[1] * L.r[k][1] + gM0[2] * L.r[k][2];
        gjw1[k] = gM1[0] * L.r[k][0] + gM1[1] * L.r[k][1] + gM1[2] * L.r[k][2];
        for (int j = 0; j < 3; ++j) G[k][j] = gM0[j] * L.jw0[k] + gM1[j] * L.jw1[k];
      }
      // rotation of the unit quaternion, then through the normalisation
      const T w = L.qn[0], x = L.qn[1], y = L.qn[2], z = L.qn[3];
      T gqn[4];
      gqn[0] = 2 * (-z * G[0][1] + y * G[0][2] + z * G[1][0] - x * G[1][2] - y * G[2][0] + x * G[2][1]);
      gqn[1] = 2 * (y * G[0][1] + z * G[0][2] + y * G[1][0] - 2 * x * G[1][1] - w * G[1][2] + z * G[2][0] +
                    w * G[2][1] - 2 * x * G[2][2]);
      gqn[2] = 2 * (-2 * y * G[0][0] + x * G[0][1] + w * G[0][2] + x * G[1][0] + z * G[1][2] - w * G[2][0] +
                    z * G[2][1] - 2 * y * G[2][2]);
      gqn[3] = 2 * (-2 * z * G[0][0] - w * G[0][1] + x * G[0][2] + w * G[1][0] - 2 * z * G[1][1] + y * G[1][2] +
                    x * G[2][0] + y * G[2][1]);
      const T dot = gqn[0] * L.qn[0] + gqn[1] * L.qn[1] + gqn[2] * L.qn[2] + gqn[3] * L.qn[3];
      for (int k = 0; k < 4; ++k) gq[k] = (gqn[k] - L.qn[k] * dot) / L.qnorm;
      // the Jacobian J W: jw0 = jx R0 - jx_z R2, jw1 = jy R1 - jy_z R2
      T gjx = 0, gjxz = 0, gjy = 0, gjyz = 0;
      for (int k = 0; k < 3; ++k) {
        gjx += gjw0[k] * T(cam.R[0][k]);
        gjxz -= gjw0[k] * T(cam.R[2][k]);
        gjy += gjw1[k] * T(cam.R[1][k]);
        gjyz -= gjw1[k] * T(cam.R[2][k]);
      }
      const T fx = T(cam.fx), fy = T(cam.fy), iz = L.inv_z;
      T g_inv_z = gjx * fx + gjxz * fx * L.tx * 2 * iz + gjy * fy + gjyz * fy * L.ty * 2 * iz;
      const T gtx = gjxz * fx * iz * iz, gty = gjyz * fy * iz * iz;
      T gx = 0, gy = 0, gz = 0;
      // tx = z * clamp(x / z): x where unclamped, z * limit where clamped
      if (L.clamp_x) gz += gtx * (L.tx * iz); else gx += gtx;
      if (L.clamp_y) gz += gty * (L.ty * iz); else gy += gty;
      gz += -g_inv_z * iz * iz;
      // u = fx x / z + cx, v = fy y / z + cy
      gx += gu * fx * iz;
      gy += gv * fy * iz;
      gz += -(gu * fx * L.x + gv * fy * L.y) * iz * iz;
      gz += g_depths[i];
      for (int j = 0; j < 3; ++j) gm[j] = T(cam.R[0][j]) * gx + T(cam.R[1][j]) * gy + T(cam.R[2][j]) * gz;
    }
  });
}

void check_input(const at::Tensor& t, const char* name, int64_t N, int64_t cols) {
  TORCH_CHECK(!t.is_cuda(), "project ext: ", name, " must be a CPU tensor");
  TORCH_CHECK(t.is_contiguous(), "project ext: ", name, " must be contiguous");
  TORCH_CHECK(t.dim() == 2 && t.size(0) == N && t.size(1) == cols, "project ext: ", name, " must be [N, ", cols, "]");
}

}  // namespace

std::vector<at::Tensor> project_forward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor viewmat,
                                        at::Tensor K, int64_t W, int64_t H, double near) {
  const int64_t N = means.size(0);
  check_input(means, "means", N, 3);
  check_input(quats, "quats", N, 4);
  check_input(scales, "scales", N, 3);
  TORCH_CHECK(quats.scalar_type() == means.scalar_type() && scales.scalar_type() == means.scalar_type(),
              "project ext: means, quats and scales must share a dtype");
  const Camera cam = make_camera(viewmat, K, W, H, near);
  auto opts = means.options();
  auto means2d = at::empty({N, 2}, opts);
  auto conics = at::empty({N, 3}, opts);
  auto depths = at::empty({N}, opts);
  auto radii = at::empty({N}, opts.dtype(at::kInt));
  auto rect = at::empty({N, 4}, opts.dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_forward", [&] {
    forward_impl<scalar_t>(cam, means.data_ptr<scalar_t>(), quats.data_ptr<scalar_t>(), scales.data_ptr<scalar_t>(), N,
                           means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(), depths.data_ptr<scalar_t>(),
                           radii.data_ptr<int32_t>(), rect.data_ptr<int32_t>());
  });
  return {means2d, conics, depths, radii, rect};
}

std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor viewmat,
                                         at::Tensor K, int64_t W, int64_t H, double near, at::Tensor g_means2d,
                                         at::Tensor g_conics, at::Tensor g_depths) {
  const int64_t N = means.size(0);
  const Camera cam = make_camera(viewmat, K, W, H, near);
  auto dt = means.scalar_type();
  auto gm2 = g_means2d.to(dt).contiguous(), gc = g_conics.to(dt).contiguous(), gd = g_depths.to(dt).contiguous();
  auto g_means = at::empty_like(means), g_quats = at::empty_like(quats), g_scales = at::empty_like(scales);
  AT_DISPATCH_FLOATING_TYPES(dt, "project_backward", [&] {
    backward_impl<scalar_t>(cam, means.data_ptr<scalar_t>(), quats.data_ptr<scalar_t>(), scales.data_ptr<scalar_t>(), N,
                            gm2.data_ptr<scalar_t>(), gc.data_ptr<scalar_t>(), gd.data_ptr<scalar_t>(),
                            g_means.data_ptr<scalar_t>(), g_quats.data_ptr<scalar_t>(), g_scales.data_ptr<scalar_t>());
  });
  return {g_means, g_quats, g_scales};
}

TORCH_LIBRARY(econsg_project, m) {
  m.def("forward", &project_forward);
  m.def("backward", &project_backward);
}
