// solve_qp's small-problem path as one C++ operator with its own autograd node (see _op.py).
//
// abnet_qp::fast_qp(H?, F, A, b, auto_method) -> (u, status) does what _fast.solve does after
// its Python-level checks: the shape, dtype, device and stride checks of _fast._call, one call
// of abnet_qp_fast (_native.c, linked into this library) and, where an input needs a gradient,
// a C++ autograd node whose backward calls abnet_qp_fast_backward. status 0: u is solve_qp's
// answer; 1: the inputs' layout is not one the C path takes; 2: the C code declined the values
// (the caller then takes the general path, as _fast does).

#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <c10/core/GradMode.h>
#include <torch/csrc/autograd/custom_function.h>
#include <torch/csrc/autograd/functions/basic_ops.h>
#include <torch/csrc/autograd/functions/utils.h>
#include <torch/library.h>

#include <array>
#include <cstdint>
#include <tuple>
#include <vector>

extern "C" {
int abnet_qp_fast(int64_t n, int64_t m, int64_t q, int f32, const void *H, int64_t sH,
                  const void *F, int64_t sF, const void *A, int64_t sA, const void *b,
                  int64_t sb, const double *lim, void *u, double *saved);
void abnet_qp_fast_backward(int64_t n, int64_t m, int64_t q, int f32, int has_H, const void *A,
                            int64_t sA, const double *saved, const void *g, int64_t gs0,
                            int64_t gs1, double *gH, int64_t gH_s, int64_t gH_len, double *gF,
                            int64_t gF_s, int64_t gF_len, double *gA, int64_t gA_s,
                            int64_t gA_len, double *gb, int64_t gb_s, int64_t gb_len);
}

namespace {

using torch::autograd::AutogradContext;
using torch::autograd::variable_list;

constexpr int64_t MAX_M = 64;  // _fast.MAX_M (abnet_qp_fast's stack arrays)

// _check.FIRST_DERIVATIVES_ONLY, the text of every refused derivative on every path
// (tests/qp/test_derivatives.py compares the two).
constexpr const char *FIRST_DERIVATIVES_ONLY =
    "solve_qp has first derivatives in reverse mode only (backward, torch.autograd.grad; its "
    "backward is once_differentiable): second derivatives (hessian, gradgradcheck, the grad of "
    "a create_graph=True gradient), forward-mode AD (forward_ad, jvp, jacfwd), torch.func "
    "transforms (vmap, grad, jacrev) and batched gradients (is_grads_batched, "
    "jacobian(vectorize=True)) are refused; solve_qp batches along leading dimensions itself";

// The tolerances of abnet_qp_fast per dtype (float64, float32) and AUTO_MAX_M for q = 1, 2, set
// once by set_limits from the Python constants.
std::array<std::array<double, 8>, 2> limits{};
std::array<int64_t, 2> auto_max_m{0, 0};
bool limits_set = false;

bool plain(const at::Tensor &t, at::ScalarType dtype) {
  return t.defined() && t.scalar_type() == dtype && t.device().is_cpu() &&
         t.layout() == at::kStrided && !t.is_neg() && !t.is_conj();
}

// Elements between consecutive samples of t flattened over `lead`, or -1 (_fast._batch_stride).
int64_t batch_stride(at::IntArrayRef shape, at::IntArrayRef strides, int64_t tail,
                     at::IntArrayRef lead) {
  const int64_t dims = static_cast<int64_t>(shape.size());
  int64_t step = 1;
  for (int64_t k = dims - 1; k > dims - 1 - tail; k--) {
    if (shape[k] != 1 && strides[k] != step) return -1;
    step *= shape[k];
  }
  const int64_t first = dims - tail;
  bool seen = false;
  int64_t flat = 0, expect = 0;
  for (int64_t k = 1; k <= static_cast<int64_t>(lead.size()); k++) {
    const int64_t size = lead[lead.size() - k];
    if (size == 1) continue;
    const int64_t stride = (k <= first && shape[first - k] != 1) ? strides[first - k] : 0;
    if (!seen) {
      flat = stride;
      seen = true;
    } else if (stride != expect) {
      return -1;
    }
    expect = stride * size;
  }
  return seen ? flat : 0;
}

// The broadcast of the leading shapes (torch.broadcast_shapes), or false where they clash.
bool broadcast(const std::vector<at::IntArrayRef> &shapes, std::vector<int64_t> &out) {
  size_t dims = 0;
  for (const auto &s : shapes) dims = std::max(dims, s.size());
  out.assign(dims, 1);
  for (const auto &s : shapes) {
    const size_t off = dims - s.size();
    for (size_t k = 0; k < s.size(); k++) {
      if (s[k] == 1) continue;
      if (out[off + k] == 1) {
        out[off + k] = s[k];
      } else if (out[off + k] != s[k]) {
        return false;
      }
    }
  }
  return true;
}

struct Layout {
  int64_t n = 0, m = 0, q = 0;
  std::vector<int64_t> lead;
  std::array<int64_t, 4> strides{};  // batch strides of H, F, A, b
};

// _fast._call after its Python-level checks: whether the C path takes these inputs.
bool layout_of(const std::optional<at::Tensor> &H, const at::Tensor &F, const at::Tensor &A,
               const at::Tensor &b, bool auto_method, Layout &L) {
  const at::ScalarType dtype = F.scalar_type();
  if (dtype != at::kDouble && dtype != at::kFloat) return false;
  const bool has_H = H.has_value() && H->defined();
  if (!plain(F, dtype) || !plain(A, dtype) || !plain(b, dtype) || (has_H && !plain(*H, dtype)))
    return false;
  if (F.dim() < 1 || A.dim() < 2 || b.dim() < 1) return false;
  const int64_t q = F.size(-1), m = A.size(-2);
  if (q < 1 || q > 2 || m < 1 || m > MAX_M || A.size(-1) != q || b.size(-1) != m) return false;
  if (auto_method && m > auto_max_m[q - 1]) return false;
  if (has_H && (H->dim() < 2 || H->size(-1) != q || H->size(-2) != q)) return false;
  const at::IntArrayRef lead_F = F.sizes().slice(0, F.dim() - 1);
  const at::IntArrayRef lead_A = A.sizes().slice(0, A.dim() - 2);
  const at::IntArrayRef lead_b = b.sizes().slice(0, b.dim() - 1);
  L.q = q;
  L.m = m;
  if (lead_A == lead_F && lead_b == lead_F &&
      (!has_H || H->sizes().slice(0, H->dim() - 2) == lead_F) && F.is_contiguous() &&
      A.is_contiguous() && b.is_contiguous() && (!has_H || H->is_contiguous())) {
    L.lead.assign(lead_F.begin(), lead_F.end());
    L.strides = {q * q, q, m * q, m};
  } else {
    std::vector<at::IntArrayRef> shapes{lead_F, lead_A, lead_b};
    if (has_H) shapes.push_back(H->sizes().slice(0, H->dim() - 2));
    if (!broadcast(shapes, L.lead)) return false;
    const int64_t sH = has_H ? batch_stride(H->sizes(), H->strides(), 2, L.lead) : 0;
    L.strides = {sH, batch_stride(F.sizes(), F.strides(), 1, L.lead),
                 batch_stride(A.sizes(), A.strides(), 2, L.lead),
                 batch_stride(b.sizes(), b.strides(), 1, L.lead)};
    for (int64_t s : L.strides)
      if (s < 0) return false;
  }
  L.n = 1;
  for (int64_t s : L.lead) L.n *= s;
  return true;
}

std::vector<int64_t> out_shape(const Layout &L) {
  std::vector<int64_t> shape(L.lead);
  shape.push_back(L.q);
  return shape;
}

int solve(const std::optional<at::Tensor> &H, const at::Tensor &F, const at::Tensor &A,
          const at::Tensor &b, const Layout &L, at::Tensor &u, double *saved) {
  const bool f32 = F.scalar_type() == at::kFloat;
  const bool has_H = H.has_value() && H->defined();
  return abnet_qp_fast(L.n, L.m, L.q, f32, has_H ? H->const_data_ptr() : nullptr, L.strides[0],
                       F.const_data_ptr(), L.strides[1], A.const_data_ptr(), L.strides[2],
                       b.const_data_ptr(), L.strides[3], limits[f32 ? 1 : 0].data(),
                       u.mutable_data_ptr(), saved);
}

}  // namespace

namespace abnet_qp {

// The autograd node: forward solves (keeping H^-1, u, the selected rows and multipliers per
// sample), backward differentiates each sample's KKT system (first derivatives only: as
// _check.first_derivatives_only, a second derivative through it raises).
struct FastQP : public torch::autograd::Function<FastQP> {
  static at::Tensor forward(AutogradContext *ctx, const std::optional<at::Tensor> &H,
                            const at::Tensor &F, const at::Tensor &A, const at::Tensor &b,
                            const Layout *L, int *status) {
    const bool has_H = H.has_value() && H->defined();
    at::Tensor u = at::empty(out_shape(*L), F.options());
    const int64_t width = (has_H ? L->q * L->q : 0) + L->q + 8;
    at::Tensor saved = at::empty({L->n * width}, F.options().dtype(at::kDouble));
    *status = solve(H, F, A, b, *L, u, saved.mutable_data_ptr<double>());
    ctx->save_for_backward({A, saved});
    // the inputs whose values backward does not read: only the edges of a create_graph pass
    // (references, not saved variables, so no version check)
    c10::List<at::Tensor> links;
    if (has_H) links.push_back(*H);
    links.push_back(F);
    links.push_back(b);
    ctx->saved_data["links"] = links;
    // [n, m, q, has_H, strides (4), lead dims, lead..., then per input (H, F, A, b): its
    //  dims (-1: absent) and sizes]
    std::vector<int64_t> meta{L->n, L->m, L->q, has_H};
    meta.insert(meta.end(), L->strides.begin(), L->strides.end());
    meta.push_back(static_cast<int64_t>(L->lead.size()));
    meta.insert(meta.end(), L->lead.begin(), L->lead.end());
    for (const at::Tensor *t : {has_H ? &*H : nullptr, &F, &A, &b}) {
      if (t == nullptr) {
        meta.push_back(-1);
        continue;
      }
      meta.push_back(t->dim());
      meta.insert(meta.end(), t->sizes().begin(), t->sizes().end());
    }
    ctx->saved_data["meta"] = std::move(meta);
    return u;
  }

  static variable_list backward(AutogradContext *ctx, variable_list grad_outputs) {
    const auto saved_tensors = ctx->get_saved_variables();
    const at::Tensor &A = saved_tensors[0], &saved = saved_tensors[1];
    const std::vector<int64_t> meta = ctx->saved_data["meta"].toIntVector();
    const int64_t n = meta[0], m = meta[1], q = meta[2];
    const bool has_H = meta[3] != 0;
    size_t pos = 8;
    const int64_t lead_dims = meta[pos++];
    const std::vector<int64_t> lead(meta.begin() + pos, meta.begin() + pos + lead_dims);
    pos += lead_dims;
    const at::ScalarType dtype = A.scalar_type();
    at::Tensor g = grad_outputs[0];
    // a batched gradient (is_grads_batched, jacobian(vectorize=True)) has no memory to read
    TORCH_CHECK(!g.key_set().has(c10::DispatchKey::Batched) &&
                    !g.key_set().has(c10::DispatchKey::FuncTorchBatched),
                FIRST_DERIVATIVES_ONLY);
    if (g.scalar_type() != dtype) g = g.to(dtype);
    g = g.contiguous();
    std::array<at::Tensor, 4> grads;
    std::array<double *, 4> ptr{nullptr, nullptr, nullptr, nullptr};
    std::array<int64_t, 4> stride{0, 0, 0, 0}, len{0, 0, 0, 0};
    const std::array<int64_t, 4> tail{2, 1, 2, 1};
    size_t edge = 0;  // (an absent H has no edge)
    for (int k = 0; k < 4; k++) {
      const int64_t dims = meta[pos++];
      if (dims < 0) continue;
      const std::vector<int64_t> shape(meta.begin() + pos, meta.begin() + pos + dims);
      pos += dims;
      if (!ctx->needs_input_grad(edge++)) continue;
      grads[k] = at::empty(shape, A.options().dtype(at::kDouble));
      ptr[k] = grads[k].mutable_data_ptr<double>();
      stride[k] = batch_stride(grads[k].sizes(), grads[k].strides(), tail[k], lead);
      len[k] = grads[k].numel();
    }
    abnet_qp_fast_backward(n, m, q, dtype == at::kFloat, has_H, A.const_data_ptr(), meta[6],
                           saved.const_data_ptr<double>(), g.const_data_ptr(), q, 1, ptr[0],
                           stride[0], len[0], ptr[1], stride[1], len[1], ptr[2], stride[2],
                           len[2], ptr[3], stride[3], len[3]);
    variable_list out(grads.begin(), grads.end());
    if (dtype != at::kDouble)
      for (auto &t : out)
        if (t.defined()) t = t.to(dtype);
    if (c10::GradMode::is_enabled()) {
      // create_graph: the gradients come out of a node that raises when differentiated, with
      // edges to the inputs and the incoming gradient, so that every second derivative
      // reaches it (as _check.first_derivatives_only)
      variable_list links{A, grad_outputs[0]};
      const c10::List<at::Tensor> inputs = ctx->saved_data["links"].toTensorList();
      for (size_t k = 0; k < inputs.size(); k++) links.push_back(inputs.get(k));
      auto error = c10::make_intrusive<torch::autograd::Error>(
          FIRST_DERIVATIVES_ONLY, torch::autograd::collect_next_edges(links));
      for (auto &t : out)
        if (t.defined()) torch::autograd::set_history(t, error);
    }
    out.push_back(at::Tensor());  // (the layout and status arguments)
    out.push_back(at::Tensor());
    return out;
  }
};

}  // namespace abnet_qp

namespace {

std::tuple<at::Tensor, int64_t> fast_qp(const std::optional<at::Tensor> &H, const at::Tensor &F,
                                        const at::Tensor &A, const at::Tensor &b,
                                        bool auto_method) {
  Layout L;
  if (!limits_set || !layout_of(H, F, A, b, auto_method, L))
    return {at::Tensor(), 1};
  const bool has_H = H.has_value() && H->defined();
  int status = 0;
  at::Tensor u;
  if (c10::GradMode::is_enabled() && (F.requires_grad() || A.requires_grad() ||
                                      b.requires_grad() || (has_H && H->requires_grad()))) {
    u = abnet_qp::FastQP::apply(H, F, A, b, &L, &status);
  } else {
    u = at::empty(out_shape(L), F.options());
    status = solve(H, F, A, b, L, u, nullptr);
  }
  return {u, status == 0 ? 0 : 2};
}

void set_limits(at::ArrayRef<double> f64, at::ArrayRef<double> f32,
                at::IntArrayRef auto_max) {
  TORCH_CHECK(f64.size() == 8 && f32.size() == 8 && auto_max.size() == 2,
              "abnet_qp::set_limits takes 8, 8 and 2 values");
  for (size_t k = 0; k < 8; k++) {
    limits[0][k] = f64[k];
    limits[1][k] = f32[k];
  }
  auto_max_m = {auto_max[0], auto_max[1]};
  limits_set = true;
}

}  // namespace

TORCH_LIBRARY(abnet_qp, lib) {
  lib.def("fast_qp(Tensor? H, Tensor F, Tensor A, Tensor b, bool auto_method) -> (Tensor, int)");
  lib.def("set_limits(float[] f64, float[] f32, int[] auto_max_m) -> ()", &set_limits);
}

TORCH_LIBRARY_IMPL(abnet_qp, CompositeImplicitAutograd, lib) {
  lib.impl("fast_qp", fast_qp);
}
