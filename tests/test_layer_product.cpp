// loca::nn::detail::layer_product, Mlp's own matrix product, against Eigen's product bit for bit:
// it exists to compute exactly what Eigen 3.4 computes, faster (see the comment above it in
// loca.hpp), so that studies trained with Eigen's product are reproduced bit for bit. This file
// is compiled into the unit tests (portable flags) and, with LOCA_NATIVE, once more for the
// machine's processor (loca_native_tests), since the rounding to match depends on the
// instruction set (AVX-512, AVX2 with FMA, SSE without it).
#include <doctest/doctest.h>

#include <cstring>
#include <string>
#include <utility>

#include "loca.hpp"

namespace nn = loca::nn;

namespace {
template <class S>
using Mat = Eigen::Matrix<S, Eigen::Dynamic, Eigen::Dynamic>;

template <class S>
Mat<S> random_matrix(loca::Rng& rng, Eigen::Index rows, Eigen::Index cols) {
  Mat<S> m(rows, cols);
  for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = static_cast<S>(rng.uniform(-1.0, 1.0));
  return m;
}

template <class A, class B>
bool same_bits(const A& a, const B& b) {
  return a.rows() == b.rows() && a.cols() == b.cols() &&
         std::memcmp(a.data(), b.data(), sizeof(typename A::Scalar) * static_cast<std::size_t>(a.size())) == 0;
}

/// Every shape of a grid: C = A B, C = A Bt^T, C = At^T B (At transposed by transpose_into), each
/// written and accumulated. Returns the number of products compared; fails on the first mismatch.
template <class S>
int compare_with_eigen() {
  loca::Rng rng(7);
  int compared = 0;
  for (int M : {4, 8, 16, 32, 48, 64, 80, 96, 128})
    for (int K : {1, 2, 3, 7, 8, 9, 15, 16, 17, 31, 32, 33, 64, 120, 256, 300, 700})
      for (int N = 1; N <= 40; ++N) {
        if (!nn::detail::layer_product_applies<S>(M, N, K)) continue;
        const Mat<S> A = random_matrix<S>(rng, M, K), B = random_matrix<S>(rng, K, N), C0 = random_matrix<S>(rng, M, N);
        const Mat<S> Bt = B.transpose(), At = A.transpose();
        Mat<S> packed(M, K);
        nn::detail::transpose_into<S>(At.data(), K, M, packed.data());
        REQUIRE(same_bits(packed, A));
        for (const bool accumulate : {false, true}) {
          const std::string shape = "M " + std::to_string(M) + ", K " + std::to_string(K) + ", N " +
                                    std::to_string(N) + (accumulate ? ", +=" : ", =");
          CAPTURE(shape);
          Mat<S> want = C0, got = C0;
          if (accumulate) want.noalias() += A * B; else want.noalias() = A * B;
          nn::detail::layer_product<S>(M, N, K, A.data(), M, B.data(), 1, K, got.data(), M, accumulate);
          REQUIRE(same_bits(got, want));
          want = C0, got = C0;
          if (accumulate) want.noalias() += A * Bt.transpose(); else want.noalias() = A * Bt.transpose();
          nn::detail::layer_product<S>(M, N, K, A.data(), M, Bt.data(), N, 1, got.data(), M, accumulate);
          REQUIRE(same_bits(got, want));
          want = C0, got = C0;
          if (accumulate) want.noalias() += At.transpose() * B; else want.noalias() = At.transpose() * B;
          nn::detail::layer_product<S>(M, N, K, packed.data(), M, B.data(), 1, K, got.data(), M, accumulate);
          REQUIRE(same_bits(got, want));
          compared += 3;
        }
      }
  return compared;
}

/// The forward and backward passes of Mlp as they were written with Eigen's products (the
/// reference the published studies were trained with), for a tanh network of any sizes.
template <class Net>
struct EigenReference {
  using S = typename Net::Scalar;
  static constexpr int L = Net::num_layers;
  std::array<Mat<S>, L + 1> a;  // a[0] the input, a[l] the output of layer l
  std::array<Mat<S>, L + 1> g;  // g[l] dL/d(pre-activation of layer l)
  Eigen::Matrix<S, Eigen::Dynamic, 1> grads;
  Mat<S> dx;

  template <int... I>
  void forward(const Net& net, const Mat<S>& x, std::integer_sequence<int, I...>) {
    a[0] = x;
    (forward_layer<I>(net), ...);
  }
  template <int I>
  void forward_layer(const Net& net) {
    typename Net::template Batch<Net::sizes[I + 1]> out(Net::sizes[I + 1], a[I].cols());
    const typename Net::template Batch<Net::sizes[I]> in = a[I];
    out.noalias() = net.template weight<I>() * in;
    const auto b = net.template bias<I>();
    if constexpr (I + 1 == L)
      out.colwise() += b;
    else
      for (Eigen::Index j = 0; j < out.cols(); ++j) out.col(j) = nn::Tanh::f((out.col(j) + b).array()).matrix();
    a[I + 1] = out;
  }
  template <int I>
  void backward_layer(Net& net, bool accumulate) {
    const typename Net::template Batch<Net::sizes[I + 1]> gl = g[I + 1];
    const typename Net::template Batch<Net::sizes[I]> al = a[I];
    Eigen::Map<Eigen::Matrix<S, nn::detail::eigen_dim(Net::sizes[I + 1]), nn::detail::eigen_dim(Net::sizes[I])>> dw(
        grads.data() + Net::offsets[I], Net::sizes[I + 1], Net::sizes[I]);
    if (accumulate)
      dw.noalias() += gl * al.transpose();
    else
      dw.noalias() = gl * al.transpose();
    if constexpr (I > 0) {
      typename Net::template Batch<Net::sizes[I]> gi(Net::sizes[I], gl.cols());
      gi.noalias() = net.template weight<I>().transpose() * gl;
      gi.array() *= nn::Tanh::df(al.array());
      g[I] = gi;
      backward_layer<I - 1>(net, accumulate);
    } else {
      typename Net::Input d(Net::inputs, gl.cols());
      d.noalias() = net.template weight<0>().transpose() * gl;
      dx = d;
    }
  }
};

/// Mlp's forward outputs, weight gradients (written and accumulated) and input gradient against
/// the reference, bit for bit, at batches 1 to 33 and a few larger ones.
template <class Net>
void compare_mlp() {
  using S = typename Net::Scalar;
  loca::Rng rng(3);
  Net net(rng);
  for (int n : {1, 2, 3, 4, 5, 7, 8, 9, 11, 12, 13, 16, 17, 23, 31, 32, 33, 64, 120, 128}) {
    CAPTURE(n);
    const Mat<S> x = random_matrix<S>(rng, Net::inputs, n), dy = random_matrix<S>(rng, Net::outputs, n);
    typename Net::Workspace ws;
    const auto& y = net.forward(x, ws);
    EigenReference<Net> ref;
    ref.forward(net, x, std::make_integer_sequence<int, Net::num_layers>{});
    REQUIRE(same_bits(y, ref.a[Net::num_layers]));
    ref.g[Net::num_layers] = dy;
    ref.grads = random_matrix<S>(rng, Net::num_parameters, 1);
    for (const bool accumulate : {false, true}) {
      CAPTURE(accumulate);
      net.gradients() = ref.grads;  // what accumulation adds to
      typename Net::Input dx;
      net.backward(ws, dy, dx, accumulate ? nn::GradMode::accumulate : nn::GradMode::overwrite);
      ref.template backward_layer<Net::num_layers - 1>(net, accumulate);
      REQUIRE(same_bits(dx, ref.dx));
      // the weight gradients (the biases' are rowwise sums, not products, and unchanged)
      for (int l = 0; l < Net::num_layers; ++l) {
        const auto begin = Net::offsets[static_cast<std::size_t>(l)];
        const auto count =
            Eigen::Index(Net::sizes[static_cast<std::size_t>(l) + 1]) * Net::sizes[static_cast<std::size_t>(l)];
        CAPTURE(l);
        REQUIRE(same_bits(net.gradients().segment(begin, count), ref.grads.segment(begin, count)));
      }
    }
  }
}
}  // namespace

TEST_CASE("layer_product: bit for bit Eigen's product over a grid of shapes, float and double") {
#if defined(EIGEN_VECTORIZE_SSE) && !EIGEN_VERSION_AT_LEAST(3, 4, 1)
  CHECK(nn::detail::LayerProduct<float>::available);  // the build it was written for: it must be used
  CHECK(nn::detail::LayerProduct<double>::available);
  CHECK(nn::detail::layer_product_applies<float>(64, 32, 64));
  CHECK(nn::detail::layer_product_applies<float>(64, 64, 11));  // a weight gradient of nonlinear Dyna Q
#endif
  if constexpr (!nn::detail::LayerProduct<float>::available) {
    MESSAGE("layer_product is not available in this build (Eigen's product is used throughout)");
    CHECK_FALSE(nn::detail::layer_product_applies<float>(64, 32, 64));
  } else {
    MESSAGE("layer_product: packets of " << nn::detail::LayerProduct<float>::P << " floats");
    CHECK(compare_with_eigen<float>() > 1000);
    CHECK(compare_with_eigen<double>() > 1000);
    // one column goes to Eigen: it computes it as a matrix-vector product, which sums in another order
    CHECK_FALSE(nn::detail::layer_product_applies<float>(64, 1, 64));
    CHECK_FALSE(nn::detail::layer_product_applies<float>(nn::detail::LayerProduct<float>::P + 1, 8, 64));
    // nor a product so small that Eigen computes each entry as a dot product
    CHECK_FALSE(nn::detail::layer_product_applies<float>(4, 2, 7));
    CHECK(nn::detail::layer_product_applies<float>(64, 2, 2));
  }
}

TEST_CASE("Mlp with layer_product: outputs and gradients bit for bit as with Eigen's products") {
  compare_mlp<nn::Mlp4x64Tanh<2, 1>>();  // reward, termination and per-action value networks
  compare_mlp<nn::Mlp4x64Tanh<2, 2>>();  // dynamics
  compare_mlp<nn::Mlp4x64Tanh<2, 3>>();  // the shared value network
  compare_mlp<nn::Mlp4x64Tanh<2, 1, double>>();
  compare_mlp<nn::Mlp<double, nn::Tanh, 3, 5, 4, 2>>();  // small fixed sizes: Eigen's coefficient-based product
  compare_mlp<nn::Mlp<float, nn::Tanh, 1, 32, 32, 1>>();  // depth 1: an outer product
  compare_mlp<nn::Mlp<double, nn::Tanh, 2, 256, 256, 1>>();  // depth 256: blocked in depth on some processors
  compare_mlp<nn::Mlp<float, nn::Tanh, 4, 320, 8>>();  // wider than max_fixed_dim: dynamic sizes
}

TEST_CASE("transpose_into: blocks of packets and the scalar remainder") {
  loca::Rng rng(5);
  for (const auto& [R, C] : {std::pair{64, 64}, std::pair{64, 2}, std::pair{1, 64}, std::pair{16, 48}, std::pair{3, 5}}) {
    const Mat<float> src = random_matrix<float>(rng, R, C);
    Mat<float> dst(C, R);
    nn::detail::transpose_into<float>(src.data(), R, C, dst.data());
    CHECK(same_bits(dst, Mat<float>(src.transpose())));
  }
}
