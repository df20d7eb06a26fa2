// loca::nn: gradients against central finite differences (double precision), Adam against
// numbers computed by hand, clipping, learning XOR and sin, save/load, target copies,
// initialisation, and the tape's operations (GRU through time, convolutions, latents, KL).
//
// Finite differences: central, h = 1e-6, in double. A gradient passes when
// |analytic - numeric| <= 1e-8 * max(1, |analytic|) for every coordinate. Truncation error is
// about h^2 = 1e-12 and rounding error about 1e-16 / h = 1e-10 for the O(1) losses used here
// (about 3e-9 for the activations at z = 30, whose values are O(30): a tolerance of 1e-9 fails
// there), so the tolerance is robust, catches any wrong term, and also a gradient computed in
// float inside a double path (relative error about 1e-7), which 1e-6 would have let through.
#include <doctest/doctest.h>

#include <cmath>
#include <cstring>
#include <functional>
#include <sstream>
#include <vector>

#include "loca.hpp"

namespace nn = loca::nn;
using Eigen::MatrixXd;

namespace {
constexpr double fd_step = 1e-6;
constexpr double fd_tolerance = 1e-8;

bool close_gradient(double analytic, double numeric) {
  return std::abs(analytic - numeric) <= fd_tolerance * std::max(1.0, std::abs(analytic));
}

MatrixXd random_matrix(Eigen::Index rows, Eigen::Index cols, loca::Rng& rng, double lo = -1.0, double hi = 1.0) {
  MatrixXd m(rows, cols);
  for (Eigen::Index i = 0; i < m.size(); ++i) m.data()[i] = rng.uniform(lo, hi);
  return m;
}

// Checks d(loss)/d(values) of a function of a flat vector, perturbing it in place.
void check_fd(Eigen::Ref<Eigen::VectorXd> values, const Eigen::VectorXd& analytic, const std::function<double()>& loss,
              const char* what) {
  REQUIRE(values.size() == analytic.size());
  int bad = 0;
  for (Eigen::Index i = 0; i < values.size(); ++i) {
    const double keep = values[i];
    values[i] = keep + fd_step;
    const double up = loss();
    values[i] = keep - fd_step;
    const double down = loss();
    values[i] = keep;
    const double numeric = (up - down) / (2 * fd_step);
    if (!close_gradient(analytic[i], numeric)) {
      if (bad++ < 5) MESSAGE(what << " coordinate " << i << ": analytic " << analytic[i] << " numeric " << numeric);
    }
  }
  CHECK_MESSAGE(bad == 0, what);
}

// Tape gradient check: build(tape, vars) returns a node; the loss is sum(R .* node) with a fixed
// random R, so every output coordinate's gradient is tested. Inputs are tape.input leaves.
using TapeBuild = std::function<nn::Var(nn::Tape<double>&, const std::vector<nn::Var>&)>;
void check_tape(std::vector<MatrixXd> inputs, const TapeBuild& build, const char* what) {
  nn::Tape<double> tape;
  auto run = [&](bool with_backward, std::vector<MatrixXd>* grads) {
    tape.clear();
    std::vector<nn::Var> vars;
    for (const auto& m : inputs) vars.push_back(tape.input(m));
    const nn::Var out = build(tape, vars);
    loca::Rng wr(999);
    const MatrixXd weights = random_matrix(tape.value(out).rows(), tape.value(out).cols(), wr);
    const nn::Var loss = tape.sum(tape.mul(out, tape.constant(weights)));
    if (with_backward) {
      tape.backward(loss);
      grads->clear();
      for (auto v : vars) grads->push_back(tape.grad(v));
    }
    return tape.value(loss)(0, 0);
  };
  std::vector<MatrixXd> grads;
  run(true, &grads);
  for (std::size_t k = 0; k < inputs.size(); ++k) {
    Eigen::Map<Eigen::VectorXd> flat(inputs[k].data(), inputs[k].size());
    const Eigen::VectorXd analytic = Eigen::Map<const Eigen::VectorXd>(grads[k].data(), grads[k].size());
    check_fd(flat, analytic, [&] { return run(false, nullptr); }, what);
  }
}

template <class Net>
double mlp_loss(const Net& net, typename Net::Workspace& ws, const MatrixXd& x, const MatrixXd& t, const Eigen::RowVectorXd& w,
                MatrixXd* dy) {
  const auto& y = net.forward(x, ws);
  MatrixXd g;
  const double value = nn::squared_error(y, t, w, g);
  if (dy) *dy = g;
  return value;
}
}  // namespace

// -- activations -------------------------------------------------------------------------------

TEST_CASE("activations: values and derivatives from the output") {
  const Eigen::ArrayXd z = (Eigen::ArrayXd(7) << -3.0, -1.0, -0.2, 0.3, 1.0, 2.5, 30.0).finished();
  auto check_act = [&](auto act, auto reference) {
    using A = decltype(act);
    const Eigen::ArrayXd y = A::f(z);
    const Eigen::ArrayXd dy = A::df(y);
    for (Eigen::Index i = 0; i < z.size(); ++i) {
      CHECK(y[i] == doctest::Approx(reference(z[i])).epsilon(1e-12));
      const double numeric = (reference(z[i] + fd_step) - reference(z[i] - fd_step)) / (2 * fd_step);
      CHECK_MESSAGE(close_gradient(dy[i], numeric), A::name << " at " << z[i]);
    }
  };
  check_act(nn::Identity{}, [](double x) { return x; });
  check_act(nn::Tanh{}, [](double x) { return std::tanh(x); });
  check_act(nn::Relu{}, [](double x) { return x > 0 ? x : 0.0; });
  check_act(nn::Elu{}, [](double x) { return x > 0 ? x : std::exp(x) - 1.0; });
  check_act(nn::Sigmoid{}, [](double x) { return 1.0 / (1.0 + std::exp(-x)); });
  check_act(nn::Softplus{}, [](double x) { return std::log(1.0 + std::exp(x)); });
  // Softplus stays finite where exp would overflow; ReLU's derivative at 0 is 0 (as PyTorch).
  const Eigen::ArrayXd big = (Eigen::ArrayXd(2) << 1000.0, -1000.0).finished();
  const Eigen::ArrayXd sp = nn::Softplus::f(big);
  CHECK(sp[0] == 1000.0);
  CHECK(sp[1] == 0.0);
  CHECK(nn::Relu::df(Eigen::ArrayXd::Zero(1))[0] == 0.0);
}

// -- Mlp ---------------------------------------------------------------------------------------

TEST_CASE_TEMPLATE("Mlp gradients match finite differences", Act, nn::Identity, nn::Tanh, nn::Relu, nn::Elu,
                   nn::Sigmoid, nn::Softplus) {
  using Net = nn::Mlp<double, Act, 3, 5, 4, 2>;
  static_assert(Net::num_parameters == 5 * 4 + 4 * 6 + 2 * 5);
  loca::Rng rng(11);
  Net net(rng);
  typename Net::Workspace ws;
  const MatrixXd x = random_matrix(3, 4, rng), t = random_matrix(2, 4, rng);
  const Eigen::RowVectorXd w = (Eigen::RowVectorXd(4) << 1.0, 0.0, 0.5, 2.0).finished();  // a masked column
  MatrixXd dy;
  mlp_loss(net, ws, x, t, w, &dy);
  typename Net::Input dx;
  net.backward(ws, dy, dx);
  const Eigen::VectorXd analytic = net.gradients();
  check_fd(net.parameters(), analytic, [&] { return mlp_loss(net, ws, x, t, w, nullptr); }, "Mlp parameters");
  MatrixXd xp = x;
  Eigen::Map<Eigen::VectorXd> flat(xp.data(), xp.size());
  const Eigen::VectorXd dx_flat = Eigen::Map<const Eigen::VectorXd>(dx.data(), dx.size());
  check_fd(flat, dx_flat, [&] { return mlp_loss(net, ws, xp, t, w, nullptr); }, "Mlp input");

  // accumulate adds a second backward pass onto the first
  mlp_loss(net, ws, x, t, w, &dy);
  net.backward(ws, dy, nn::GradMode::accumulate);
  CHECK((net.gradients() - 2.0 * analytic).cwiseAbs().maxCoeff() < 1e-12);
}

TEST_CASE("Mlp wider than max_fixed_dim: dynamic sizes, same gradients") {
  using Net = nn::Mlp<double, nn::Softplus, 2, 300, 3>;  // 300 > max_fixed_dim: dynamic rows
  static_assert(Net::Batch<300>::RowsAtCompileTime == Eigen::Dynamic);
  static_assert(Net::Batch<3>::RowsAtCompileTime == 3);
  loca::Rng rng(12);
  Net net(rng);
  Net::Workspace ws;
  const MatrixXd x = random_matrix(2, 3, rng), t = random_matrix(3, 3, rng);
  const Eigen::RowVectorXd w = Eigen::RowVectorXd::Ones(3);
  MatrixXd dy;
  mlp_loss(net, ws, x, t, w, &dy);
  net.backward(ws, dy);
  const Eigen::VectorXd analytic = net.gradients();
  check_fd(net.parameters(), analytic, [&] { return mlp_loss(net, ws, x, t, w, nullptr); }, "wide Mlp parameters");
}

TEST_CASE("Mlp: layout of the flat parameter vector, float agrees with double") {
  using NetD = nn::Mlp4x64Tanh<2, 6, double>;
  using NetF = nn::Mlp4x64Tanh<2, 6, float>;
  static_assert(NetD::num_parameters == (64 * 2 + 64) + 3 * (64 * 64 + 64) + (6 * 64 + 6));
  loca::Rng rng(3);
  NetD d(rng);
  NetF f;
  f.parameters() = d.parameters().cast<float>();
  // weight<1> starts after layer 0's weight and bias; bias<0> right after weight<0>.
  CHECK(d.weight<1>()(0, 0) == d.parameters()[64 * 2 + 64]);
  CHECK(d.bias<0>()(3) == d.parameters()[64 * 2 + 3]);
  CHECK(d.weight<0>()(5, 1) == d.parameters()[64 + 5]);  // column-major
  const MatrixXd x = random_matrix(2, 32, rng);
  NetD::Workspace wd;
  NetF::Workspace wf;
  const MatrixXd yd = d.forward(x, wd);
  const Eigen::MatrixXf yf = f.forward(x.cast<float>(), wf);
  CHECK((yd - yf.cast<double>()).cwiseAbs().maxCoeff() < 1e-5);
  // a manual forward pass with plain Eigen agrees
  MatrixXd a = x;
  for (int l = 0; l < 5; ++l) {
    MatrixXd z;
    switch (l) {
      case 0: z = (d.weight<0>() * a).colwise() + d.bias<0>(); break;
      case 1: z = (d.weight<1>() * a).colwise() + d.bias<1>(); break;
      case 2: z = (d.weight<2>() * a).colwise() + d.bias<2>(); break;
      case 3: z = (d.weight<3>() * a).colwise() + d.bias<3>(); break;
      default: z = (d.weight<4>() * a).colwise() + d.bias<4>(); break;
    }
    a = l < 4 ? MatrixXd(z.array().tanh()) : z;
  }
  CHECK((a - yd).cwiseAbs().maxCoeff() < 1e-12);
  CHECK_THROWS_AS(d.forward(MatrixXd::Zero(3, 2), wd), loca::Error);
  MatrixXd bad_dy = MatrixXd::Zero(6, 31);
  CHECK_THROWS_AS(d.backward(wd, bad_dy), loca::Error);
}

TEST_CASE("Mlp: PyTorch initialisation bounds, statistics and determinism") {
  using Net = nn::Mlp4x64Tanh<2, 6, double>;
  loca::Rng r1(42), r2(42), r3(43);
  Net a(r1), b(r2), c(r3);
  CHECK(a.parameters() == b.parameters());
  CHECK(a.parameters() != c.parameters());
  for (int l = 0; l < Net::num_layers; ++l) {
    const auto fan_in = static_cast<double>(Net::sizes[static_cast<std::size_t>(l)]);
    const double bound = 1.0 / std::sqrt(fan_in);
    const auto seg = a.parameters().segment(Net::offsets[static_cast<std::size_t>(l)],
                                            Net::offsets[static_cast<std::size_t>(l) + 1] - Net::offsets[static_cast<std::size_t>(l)]);
    CHECK(seg.cwiseAbs().maxCoeff() <= bound);
    CHECK(seg.cwiseAbs().maxCoeff() > 0.9 * bound);
    if (seg.size() > 1000) {  // U(-b, b): mean 0, variance b^2 / 3
      const double mean = seg.mean(), var = (seg.array() - mean).square().mean();
      CHECK(std::abs(mean) < 0.05 * bound);
      // scale(0): a relative 5 % (about 3.6 standard errors for 4,160 values); doctest's default
      // scale of 1 would make it an absolute 0.05, above the variance itself (0.0052).
      CHECK(var == doctest::Approx(bound * bound / 3).epsilon(0.05).scale(0));
    }
  }
}

TEST_CASE("Mlp: the paper code's Kaiming-uniform initialisation (tanh gain, zero biases)") {
  using Net = nn::Mlp4x64Tanh<2, 3, double>;
  Net a, b;
  loca::Rng r1(7), r2(7);
  a.init_kaiming_uniform(r1);
  b.init_kaiming_uniform(r2);
  CHECK(a.parameters() == b.parameters());
  for (int l = 0; l < Net::num_layers; ++l) {
    CAPTURE(l);
    const auto fan_in = static_cast<double>(Net::sizes[static_cast<std::size_t>(l)]);
    // torch.nn.init.kaiming_uniform_: bound = gain * sqrt(3 / fan_in); gain 5/3 (tanh) for the
    // hidden layers, sqrt(2) (its default, leaky_relu with a = 0) for the output layer.
    const double gain = l + 1 == Net::num_layers ? std::sqrt(2.0) : 5.0 / 3.0;
    const double bound = gain * std::sqrt(3.0 / fan_in);
    const Eigen::Index w0 = Net::offsets[static_cast<std::size_t>(l)];
    const Eigen::Index nw = Eigen::Index(Net::sizes[static_cast<std::size_t>(l) + 1]) * Net::sizes[static_cast<std::size_t>(l)];
    const Eigen::Index nb = Net::sizes[static_cast<std::size_t>(l) + 1];
    const auto w = a.parameters().segment(w0, nw);
    CHECK(w.cwiseAbs().maxCoeff() <= bound);
    CHECK(w.cwiseAbs().maxCoeff() > 0.9 * bound);
    CHECK(a.parameters().segment(w0 + nw, nb).isZero(0.0));
    if (nw > 1000) {  // U(-bound, bound): mean 0, variance bound^2 / 3
      const double mean = w.mean(), var = (w.array() - mean).square().mean();
      CHECK(std::abs(mean) < 0.05 * bound);
      CHECK(var == doctest::Approx(bound * bound / 3).epsilon(0.05).scale(0));
    }
  }
  loca::Rng r3(1);
  CHECK_THROWS_AS(a.init_kaiming_uniform(r3, 0.0), loca::Error);
}

// -- losses ------------------------------------------------------------------------------------

TEST_CASE("losses: values by hand and gradients against finite differences") {
  loca::Rng rng(5);
  SUBCASE("squared error, weighted") {
    MatrixXd p(2, 2), t(2, 2), g;
    p << 1, 2, 3, 4;
    t << 0, 2, 1, 1;
    const Eigen::RowVector2d w(1.0, 0.5);
    // column 0: (1 + 4)/2 = 2.5; column 1: (0 + 9)/2 * 0.5 = 2.25
    CHECK(nn::squared_error(p, t, w, g) == doctest::Approx(4.75));
    CHECK(g(1, 1) == doctest::Approx(1.5));
    CHECK(nn::squared_error(p, t, g) == doctest::Approx(7.0));
    CHECK(g(1, 1) == doctest::Approx(3.0));
  }
  SUBCASE("binary cross-entropy from logits: stable and correct") {
    MatrixXd x(1, 4), t(1, 4), g;
    x << 0.0, 2.0, 50.0, -800.0;
    t << 1.0, 0.0, 1.0, 1.0;
    const double v = nn::bce_with_logits(x, t, g);
    // log 2 + (2 + log(1 + e^-2)) + log(1 + e^-50) + 800
    CHECK(v == doctest::Approx(std::log(2.0) + 2.0 + std::log1p(std::exp(-2.0)) + std::log1p(std::exp(-50.0)) + 800.0));
    CHECK(std::isfinite(v));
    CHECK(g(0, 0) == doctest::Approx(-0.5));
    CHECK(g(0, 3) == doctest::Approx(-1.0));
    MatrixXd xs = random_matrix(3, 4, rng, -3, 3), ts = random_matrix(3, 4, rng, 0, 1);
    const Eigen::RowVectorXd w = random_matrix(1, 4, rng, 0, 1);
    nn::bce_with_logits(xs, ts, w, g);
    Eigen::Map<Eigen::VectorXd> flat(xs.data(), xs.size());
    check_fd(flat, Eigen::Map<Eigen::VectorXd>(g.data(), g.size()), [&] {
      MatrixXd dummy;
      return nn::bce_with_logits(xs, ts, w, dummy);
    }, "bce");
  }
  SUBCASE("Gaussian negative log-likelihood") {
    MatrixXd m(1, 1), s(1, 1), t(1, 1), gm, gs;
    m << 1.0;
    s << 2.0;
    t << 2.0;
    // log 2 + (1/2)^2 / 2 + log(2 pi) / 2
    CHECK(nn::gaussian_nll(m, s, t, gm, gs) == doctest::Approx(std::log(2.0) + 0.125 + 0.5 * std::log(2 * M_PI)));
    MatrixXd mm = random_matrix(2, 3, rng), ss = random_matrix(2, 3, rng, 0.3, 2.0), tt = random_matrix(2, 3, rng);
    nn::gaussian_nll(mm, ss, tt, gm, gs);
    MatrixXd dummy1, dummy2;
    auto f = [&] { return nn::gaussian_nll(mm, ss, tt, dummy1, dummy2); };
    check_fd(Eigen::Map<Eigen::VectorXd>(mm.data(), mm.size()), Eigen::Map<Eigen::VectorXd>(gm.data(), gm.size()), f, "nll mean");
    check_fd(Eigen::Map<Eigen::VectorXd>(ss.data(), ss.size()), Eigen::Map<Eigen::VectorXd>(gs.data(), gs.size()), f, "nll std");
  }
  SUBCASE("KL between diagonal Gaussians") {
    MatrixXd m1(2, 1), s1(2, 1), m2(2, 1), s2(2, 1), g1, g2, g3, g4;
    m1 << 0.0, 0.5;
    s1 << 1.0, 0.7;
    m2 << 1.0, 0.5;
    s2 << 2.0, 0.7;
    // KL(N(0,1) || N(1,4)) = log 2 + (1 + 1)/8 - 1/2; the second dimension is identical: 0
    CHECK(nn::kl_diag_gaussian(m1, s1, m2, s2, g1, g2, g3, g4) == doctest::Approx(std::log(2.0) + 0.25 - 0.5));
    CHECK(g1(1, 0) == doctest::Approx(0.0));
    MatrixXd a = random_matrix(2, 3, rng), b = random_matrix(2, 3, rng, 0.3, 2.0), c = random_matrix(2, 3, rng),
             d = random_matrix(2, 3, rng, 0.3, 2.0);
    nn::kl_diag_gaussian(a, b, c, d, g1, g2, g3, g4);
    MatrixXd x1, x2, x3, x4;
    auto f = [&] { return nn::kl_diag_gaussian(a, b, c, d, x1, x2, x3, x4); };
    check_fd(Eigen::Map<Eigen::VectorXd>(a.data(), a.size()), Eigen::Map<Eigen::VectorXd>(g1.data(), 6), f, "kl m1");
    check_fd(Eigen::Map<Eigen::VectorXd>(b.data(), b.size()), Eigen::Map<Eigen::VectorXd>(g2.data(), 6), f, "kl s1");
    check_fd(Eigen::Map<Eigen::VectorXd>(c.data(), c.size()), Eigen::Map<Eigen::VectorXd>(g3.data(), 6), f, "kl m2");
    check_fd(Eigen::Map<Eigen::VectorXd>(d.data(), d.size()), Eigen::Map<Eigen::VectorXd>(g4.data(), 6), f, "kl s2");
  }
}

TEST_CASE("action heads: gather and scatter") {
  MatrixXd y(6, 3);  // 3 heads of size 2
  for (Eigen::Index i = 0; i < y.size(); ++i) y.data()[i] = static_cast<double>(i);
  const std::vector<int> actions{2, 0, 1};
  MatrixXd h;
  nn::gather_heads(y, actions, 2, h);
  CHECK(h(0, 0) == 4.0);
  CHECK(h(1, 0) == 5.0);
  CHECK(h(0, 1) == 6.0);
  CHECK(h(1, 2) == 15.0);
  MatrixXd g;
  nn::scatter_heads(h, actions, 3, g);
  CHECK(g.rows() == 6);
  CHECK(g.col(0).sum() == 9.0);
  CHECK(g(4, 0) == 4.0);
  CHECK(g(0, 0) == 0.0);
  CHECK(g(3, 2) == 15.0);
  const std::vector<int> bad{3, 0, 1};
  CHECK_THROWS_AS(nn::gather_heads(y, bad, 2, h), loca::Error);
}

// -- optimisation ------------------------------------------------------------------------------

TEST_CASE("Adam: two steps against numbers computed by hand") {
  // lr 0.1, PyTorch defaults otherwise; p0 = (1, -2); g1 = (0.5, -1); g2 = (0.25, 2).
  // Step 1: m = 0.1 g1 = (0.05, -0.1); v = 0.001 g1^2 = (0.00025, 0.001);
  //   bias corrections 1 - 0.9 = 0.1 and 1 - 0.999 = 0.001, so m/0.1 = (0.5, -1) and
  //   sqrt(v)/sqrt(0.001) = (0.5, 1); p1 = p0 - 0.1 * (0.5/(0.5+1e-8), -1/(1+1e-8))
  //   = (0.900000002, -1.900000001) (to 9 decimals: 0.1 * 1e-8/0.5 = 2e-9).
  // Step 2: m = 0.9 m + 0.1 g2 = (0.07, 0.11); v = 0.999 v + 0.001 g2^2 = (0.00031225, 0.004999);
  //   corrections 0.19 and 0.001999; m^ = (0.368421052631579, 0.578947368421053);
  //   sqrt(v^) = (sqrt(0.156203101550775), sqrt(2.500750375187594)) = (0.395225380701664, 1.581376101750496);
  //   step = 0.1 m^/(sqrt(v^) + 1e-8) = (0.0932179615, 0.0366103525), so
  //   p2 = (0.8067820405, -1.9366103535).
  nn::Adam<double> adam(2, nn::AdamParams{.lr = 0.1});
  Eigen::VectorXd p(2), g(2);
  p << 1.0, -2.0;
  g << 0.5, -1.0;
  adam.step(p, g);
  CHECK(p[0] == doctest::Approx(0.900000002).epsilon(1e-12));
  CHECK(p[1] == doctest::Approx(-1.900000001).epsilon(1e-12));
  g << 0.25, 2.0;
  adam.step(p, g);
  CHECK(adam.first_moment()[0] == doctest::Approx(0.07).epsilon(1e-14));
  CHECK(adam.second_moment()[1] == doctest::Approx(0.004999).epsilon(1e-14));
  CHECK(p[0] == doctest::Approx(0.900000002 - 0.1 * 0.368421052631579 / (0.395225380701664 + 1e-8)).epsilon(1e-12));
  CHECK(p[1] == doctest::Approx(-1.900000001 - 0.1 * 0.578947368421053 / (1.581376101750496 + 1e-8)).epsilon(1e-12));
  CHECK(p[0] == doctest::Approx(0.8067820405).epsilon(1e-9));
  CHECK(p[1] == doctest::Approx(-1.9366103535).epsilon(1e-9));
  CHECK(adam.steps() == 2);

  // weight decay 0.5 adds 0.5 p to the gradient: g = 0.5 + 0.5 * 1 = 1 -> the first step is lr * 1/(1 + 1e-8)
  nn::Adam<double> wd(1, nn::AdamParams{.lr = 0.01, .weight_decay = 0.5});
  Eigen::VectorXd q(1), h(1);
  q << 1.0;
  h << 0.5;
  wd.step(q, h);
  CHECK(wd.first_moment()[0] == doctest::Approx(0.1));
  CHECK(q[0] == doctest::Approx(1.0 - 0.01 / (1.0 + 1e-8)).epsilon(1e-14));

  // float follows the same formulas
  nn::Adam<float> af(2, nn::AdamParams{.lr = 0.1});
  Eigen::VectorXf pf(2), gf(2);
  pf << 1.0f, -2.0f;
  gf << 0.5f, -1.0f;
  af.step(pf, gf);
  gf << 0.25f, 2.0f;
  af.step(pf, gf);
  CHECK(pf[0] == doctest::Approx(0.8067820405).epsilon(1e-6));
  CHECK_THROWS_AS(nn::Adam<double>(2, nn::AdamParams{.beta1 = 1.0}), loca::Error);
}

TEST_CASE("Adam: a vector of several chunks is updated element by element as a one-element Adam") {
  // step() works in chunks of 512 values; 1,301 parameters end in a partial chunk.
  for (double decay : {0.0, 0.1}) {
    CAPTURE(decay);
    const Eigen::Index n = 1301;
    const nn::AdamParams params{.lr = 0.01, .weight_decay = decay};
    loca::Rng rng(5);
    Eigen::VectorXd p(n), g1(n), g2(n);
    for (Eigen::Index i = 0; i < n; ++i) p[i] = rng.uniform(-1.0, 1.0), g1[i] = rng.normal(), g2[i] = rng.normal();
    const Eigen::VectorXd p0 = p;
    nn::Adam<double> adam(n, params);
    adam.step(p, g1);
    adam.step(p, g2);
    int differing = 0;
    for (Eigen::Index i = 0; i < n; ++i) {
      nn::Adam<double> one(1, params);
      Eigen::VectorXd q(1), h(1);
      q << p0[i];
      h << g1[i];
      one.step(q, h);
      h << g2[i];
      one.step(q, h);
      if (std::abs(q[0] - p[i]) > 1e-12 * std::max(1.0, std::abs(q[0])) ||
          std::abs(one.second_moment()[0] - adam.second_moment()[i]) > 1e-15)
        ++differing;
    }
    CHECK(differing == 0);
    CHECK((p - p0).cwiseAbs().minCoeff() > 0.0);  // every element moved
  }
}

TEST_CASE("clip_grad_norm as torch.nn.utils.clip_grad_norm_") {
  nn::Mlp<double, nn::Tanh, 1, 1> a, b;  // 2 parameters each
  a.gradients() << 3.0, 0.0;
  b.gradients() << 0.0, 4.0;
  CHECK(nn::clip_grad_norm(10.0, a, b) == doctest::Approx(5.0));
  CHECK(a.gradients()[0] == 3.0);  // below the limit: untouched
  const double norm = nn::clip_grad_norm(1.0, a, b);
  CHECK(norm == doctest::Approx(5.0));
  CHECK(a.gradients()[0] == doctest::Approx(3.0 / (5.0 + 1e-6)).epsilon(1e-14));
  CHECK(b.gradients()[1] == doctest::Approx(4.0 / (5.0 + 1e-6)).epsilon(1e-14));
  CHECK(std::hypot(a.gradients()[0], b.gradients()[1]) < 1.0);
}

TEST_CASE("Mlp learns XOR") {
  // 2-8-1 tanh, binary cross-entropy from logits, full batch, Adam lr 0.05, 600 steps.
  // Stated requirement: every sigmoid output within 0.1 of its target.
  using Net = nn::Mlp<double, nn::Tanh, 2, 8, 1>;
  loca::Rng rng(1);
  Net net(rng);
  Net::Workspace ws;
  nn::Adam<double> adam(net, nn::AdamParams{.lr = 0.05});
  MatrixXd x(2, 4), t(1, 4), g;
  x << 0, 0, 1, 1, 0, 1, 0, 1;
  t << 0, 1, 1, 0;
  for (int step = 0; step < 600; ++step) {
    nn::bce_with_logits(net.forward(x, ws), t, g);
    net.backward(ws, g);
    adam.step(net);
  }
  const MatrixXd y = net.forward(x, ws);
  for (int j = 0; j < 4; ++j) CHECK(std::abs(1.0 / (1.0 + std::exp(-y(0, j))) - t(0, j)) < 0.1);
}

TEST_CASE("Mlp learns sin on [-pi, pi]") {
  // 1-32-32-1 tanh in float, 64 evenly spaced training points, squared error averaged over the
  // batch, Adam lr 0.01, 2000 full-batch steps. Stated requirement: max |error| < 0.05 on 201
  // evenly spaced test points (between and at the training points).
  using Net = nn::Mlp<float, nn::Tanh, 1, 32, 32, 1>;
  loca::Rng rng(2);
  Net net(rng);
  Net::Workspace ws;
  nn::Adam<float> adam(net, nn::AdamParams{.lr = 0.01});
  const int n = 64;
  Eigen::MatrixXf x(1, n), t(1, n), g;
  for (int j = 0; j < n; ++j) {
    x(0, j) = static_cast<float>(-M_PI + 2 * M_PI * j / (n - 1));
    t(0, j) = std::sin(x(0, j));
  }
  const Eigen::RowVectorXf w = Eigen::RowVectorXf::Constant(n, 1.0f / n);
  for (int step = 0; step < 2000; ++step) {
    nn::squared_error(net.forward(x, ws), t, w, g);
    net.backward(ws, g);
    adam.step(net);
  }
  Eigen::MatrixXf xt(1, 201);
  for (int j = 0; j < 201; ++j) xt(0, j) = static_cast<float>(-M_PI + 2 * M_PI * j / 200);
  Net::Workspace wt;
  const Eigen::MatrixXf y = net.forward(xt, wt);
  const float err = (y.array() - xt.array().sin()).abs().maxCoeff();
  MESSAGE("sin regression max error " << err);
  CHECK(err < 0.05f);
}

TEST_CASE("save and load: bit-exact parameters and Adam state, identical next update") {
  using Net = nn::Mlp4x64Tanh<2, 3, float>;
  loca::Rng rng(8);
  Net net(rng);
  Net::Workspace ws;
  // Every hyperparameter differs from its default, so that loading must restore each of them.
  const nn::AdamParams hp{.lr = 2e-3, .beta1 = 0.8, .beta2 = 0.99, .eps = 1e-6, .weight_decay = 0.01};
  nn::Adam<float> adam(net, hp);
  const Eigen::MatrixXf x = random_matrix(2, 32, rng).cast<float>(), t = random_matrix(3, 32, rng).cast<float>();
  Eigen::MatrixXf g;
  auto train_step = [&](Net& n, Net::Workspace& w, nn::Adam<float>& a) {
    nn::squared_error(n.forward(x, w), t, g);
    n.backward(w, g);
    a.step(n);
  };
  for (int i = 0; i < 3; ++i) train_step(net, ws, adam);

  std::stringstream s1, s2;
  loca::save_state(s1, net, "net");
  loca::save_state(s2, adam, "adam");
  Net copy;
  nn::Adam<float> adam_copy;
  loca::load_state(s1, copy, "net");
  loca::load_state(s2, adam_copy, "adam");
  auto same_bits = [](const Eigen::VectorXf& a, const Eigen::VectorXf& b) {
    return a.size() == b.size() && std::memcmp(a.data(), b.data(), sizeof(float) * static_cast<std::size_t>(a.size())) == 0;
  };
  CHECK(same_bits(copy.parameters(), net.parameters()));
  CHECK(same_bits(adam_copy.first_moment(), adam.first_moment()));
  CHECK(same_bits(adam_copy.second_moment(), adam.second_moment()));
  CHECK(adam_copy.steps() == 3);
  CHECK(adam_copy.params().lr == hp.lr);
  CHECK(adam_copy.params().beta1 == hp.beta1);
  CHECK(adam_copy.params().beta2 == hp.beta2);
  CHECK(adam_copy.params().eps == hp.eps);
  CHECK(adam_copy.params().weight_decay == hp.weight_decay);
  Net::Workspace ws2;
  train_step(net, ws, adam);
  train_step(copy, ws2, adam_copy);
  CHECK(same_bits(copy.parameters(), net.parameters()));

  // the file's size is as documented: header, then 4-byte floats
  std::stringstream s3;
  loca::save_state(s3, net, "net");
  const std::string bytes = s3.str();
  const std::size_t header = 8 + 4 + 4 + (8 + 3);  // magic, format, version, kind "net"
  const std::size_t body = 4 + (8 + Net::layout().size()) + 8 + 8 + 4 * static_cast<std::size_t>(Net::num_parameters);
  CHECK(bytes.size() == header + body + 4);  // and the CRC-32 last

  // a different architecture refuses the file
  std::stringstream s4(bytes);
  nn::Mlp4x64Tanh<2, 6, float> other;
  CHECK_THROWS_AS(loca::load_state(s4, other, "net"), loca::Error);
  // a truncated file is refused
  std::stringstream s5(bytes.substr(0, bytes.size() - 10));
  Net victim;
  CHECK_THROWS_AS(loca::load_state(s5, victim, "net"), loca::Error);
}

TEST_CASE("target network: copy_parameters copies, and only when called") {
  using Net = nn::Mlp4x64Tanh<2, 3, float>;
  loca::Rng rng(9);
  Net net(rng), target;
  nn::copy_parameters(net, target);
  CHECK(target.parameters() == net.parameters());
  Net::Workspace a, b;
  const Eigen::MatrixXf x = random_matrix(2, 8, rng).cast<float>();
  CHECK(net.forward(x, a) == target.forward(x, b));
  nn::Adam<float> adam(net);
  Eigen::MatrixXf g = Eigen::MatrixXf::Ones(3, 8);
  net.forward(x, a);
  net.backward(a, g);
  adam.step(net);
  CHECK(target.parameters() != net.parameters());
  nn::copy_parameters(net, target);
  CHECK(target.parameters() == net.parameters());
}

// -- tape --------------------------------------------------------------------------------------

TEST_CASE("tape: elementwise, structural and reduction operations") {
  loca::Rng rng(21);
  const MatrixXd a = random_matrix(3, 4, rng), b = random_matrix(3, 4, rng), c = random_matrix(4, 2, rng);
  const MatrixXd col = random_matrix(3, 1, rng), row = random_matrix(1, 4, rng), pos = random_matrix(3, 4, rng, 0.2, 2),
               pos2 = random_matrix(3, 4, rng, 0.2, 2);
  using T = nn::Tape<double>;
  using V = const std::vector<nn::Var>&;
  check_tape({a, c}, [](T& t, V v) { return t.matmul(v[0], v[1]); }, "matmul");
  check_tape({a, b}, [](T& t, V v) { return t.add(v[0], v[1]); }, "add");
  check_tape({a, b}, [](T& t, V v) { return t.sub(v[0], v[1]); }, "sub");
  check_tape({a, b}, [](T& t, V v) { return t.mul(v[0], v[1]); }, "mul");
  check_tape({a}, [](T& t, V v) { return t.mul(v[0], v[0]); }, "mul of a node with itself");
  check_tape({a}, [](T& t, V v) { return t.scale(t.add_scalar(v[0], 0.5), -1.5); }, "scale, add_scalar");
  check_tape({a, col}, [](T& t, V v) { return t.add_bias(v[0], v[1]); }, "add_bias");
  check_tape({a, col}, [](T& t, V v) { return t.mul_column(v[0], v[1]); }, "mul_column");
  check_tape({a, row}, [](T& t, V v) { return t.mul_row(v[0], v[1]); }, "mul_row");
  for (auto kind : {nn::ActivationKind::identity, nn::ActivationKind::tanh, nn::ActivationKind::relu,
                    nn::ActivationKind::elu, nn::ActivationKind::sigmoid, nn::ActivationKind::softplus})
    check_tape({a}, [kind](T& t, V v) { return t.activation(v[0], kind); }, "activation");
  check_tape({a}, [](T& t, V v) { return t.exp(v[0]); }, "exp");
  check_tape({pos}, [](T& t, V v) { return t.log(v[0]); }, "log");
  check_tape({a}, [](T& t, V v) { return t.square(v[0]); }, "square");
  check_tape({a, b}, [](T& t, V v) { return t.concat_rows(v[0], t.slice_rows(v[1], 1, 2)); }, "concat/slice rows");
  check_tape({a, b}, [](T& t, V v) { return t.concat_cols(t.slice_cols(v[0], 1, 3), v[1]); }, "concat/slice cols");
  check_tape({a}, [](T& t, V v) { return t.concat_rows(t.sum(v[0]), t.mean(v[0])); }, "sum, mean");
  check_tape({a}, [](T& t, V v) { return t.sum_features(v[0]); }, "sum_features");
  check_tape({a}, [](T& t, V v) { return t.sum_batch(v[0]); }, "sum_batch");
  check_tape({a}, [](T& t, V v) { return t.clamp_min(v[0], 0.3); }, "clamp_min");
  check_tape({a, b}, [](T& t, V v) { return t.squared_error(v[0], v[1]); }, "squared_error");
  check_tape({a, pos}, [](T& t, V v) { return t.bce_with_logits(t.scale(v[0], 3.0), t.scale(v[1], 0.4)); }, "bce");
  check_tape({a, pos, b}, [](T& t, V v) { return t.gaussian_nll(v[0], v[1], v[2]); }, "gaussian_nll");
  check_tape({a, pos, b, pos2}, [](T& t, V v) { return t.kl_diag_gaussian(v[0], v[1], v[2], v[3]); },
             "kl_diag_gaussian");

  // stop_gradient: the value passes, no gradient
  nn::Tape<double> t;
  const auto x = t.input(a);
  const auto y = t.add(t.stop_gradient(t.square(x)), x);
  t.backward(t.sum(y));
  CHECK(t.value(y).isApprox(a.array().square().matrix() + a));
  CHECK(t.grad(x).isApprox(MatrixXd::Ones(3, 4)));
  CHECK_THROWS_AS(t.backward(y), loca::Error);  // not 1 x 1
  CHECK_THROWS_AS(t.matmul(x, x), loca::Error);
}

TEST_CASE("tape: categorical log-softmax and KL") {
  loca::Rng rng(22);
  using T = nn::Tape<double>;
  using V = const std::vector<nn::Var>&;
  const MatrixXd p = random_matrix(6, 3, rng, -2, 2), q = random_matrix(6, 3, rng, -2, 2);  // 2 groups of 3
  check_tape({p}, [](T& t, V v) { return t.log_softmax(v[0], 3); }, "log_softmax");
  check_tape({p, q}, [](T& t, V v) { return t.kl_categorical(v[0], v[1], 3); }, "kl_categorical");
  // by hand: p = softmax(0, ln 3) = (1/4, 3/4), q uniform: KL = 1/4 ln(1/2) + 3/4 ln(3/2)
  nn::Tape<double> t;
  MatrixXd lp(2, 1), lq(2, 1);
  lp << 0.0, std::log(3.0);
  lq << 5.0, 5.0;
  const auto kl = t.kl_categorical(t.constant(lp), t.constant(lq), 2);
  CHECK(t.value(kl)(0, 0) == doctest::Approx(0.25 * std::log(0.5) + 0.75 * std::log(1.5)));
  const auto ls = t.log_softmax(t.constant(lp), 2);
  CHECK(t.value(ls)(1, 0) == doctest::Approx(std::log(0.75)));
}

TEST_CASE("tape: reparameterised Gaussian sample") {
  loca::Rng rng(23);
  const MatrixXd m = random_matrix(3, 4, rng), s = random_matrix(3, 4, rng, 0.2, 2.0);
  // the same seed draws the same noise, so the sample is a smooth function of (m, s)
  check_tape({m, s}, [](nn::Tape<double>& t, const std::vector<nn::Var>& v) {
    loca::Rng noise(7);
    return t.sample_gaussian(v[0], v[1], noise);
  }, "sample_gaussian");
  nn::Tape<double> t;
  loca::Rng noise(7), ref(7);
  const auto z = t.sample_gaussian(t.constant(m), t.constant(s), noise);
  for (Eigen::Index j = 0; j < 4; ++j)
    for (Eigen::Index i = 0; i < 3; ++i) CHECK(t.value(z)(i, j) == doctest::Approx(m(i, j) + s(i, j) * ref.normal()));
  CHECK(noise == ref);  // exactly 12 normals drawn
}

TEST_CASE("tape: straight-through one-hot categorical sample") {
  loca::Rng rng(24);
  // values: one 1 per group; frequencies follow softmax(logits)
  MatrixXd logits(6, 20000);
  for (Eigen::Index j = 0; j < logits.cols(); ++j) logits.col(j) << 0.0, 1.0, -1.0, 2.0, 2.0, -3.0;
  nn::Tape<double> t;
  const auto s = t.sample_onehot(t.constant(logits), 3, rng);
  const MatrixXd v = t.value(s);
  CHECK((v.array() == 0.0 || v.array() == 1.0).all());
  CHECK((v.topRows(3).colwise().sum().array() == 1.0).all());
  CHECK((v.bottomRows(3).colwise().sum().array() == 1.0).all());
  const Eigen::VectorXd freq = v.rowwise().sum() / static_cast<double>(v.cols());
  const double e0 = std::exp(0.0), e1 = std::exp(1.0), e2 = std::exp(-1.0);
  // Within 5 standard errors of softmax(logits) (0.015-0.018 for these p; 0.0015 for p = 0.0034).
  const auto within = [&](double f, double p) { return std::abs(f - p) < 5 * std::sqrt(p * (1 - p) / static_cast<double>(v.cols())); };
  CHECK(within(freq[0], e0 / (e0 + e1 + e2)));
  CHECK(within(freq[1], e1 / (e0 + e1 + e2)));
  CHECK(within(freq[3], std::exp(2.0) / (2 * std::exp(2.0) + std::exp(-3.0))));
  CHECK(within(freq[5], std::exp(-3.0) / (2 * std::exp(2.0) + std::exp(-3.0))));

  // gradient: that of softmax(logits) (the straight-through estimator), whatever was sampled
  const MatrixXd x = random_matrix(6, 4, rng, -2, 2), w = random_matrix(6, 4, rng);
  nn::Tape<double> t1, t2;
  const auto x1 = t1.input(x);
  loca::Rng r(5);
  t1.backward(t1.sum(t1.mul(t1.sample_onehot(x1, 3, r), t1.constant(w))));
  const auto x2 = t2.input(x);
  t2.backward(t2.sum(t2.mul(t2.exp(t2.log_softmax(x2, 3)), t2.constant(w))));
  CHECK((t1.grad(x1) - t2.grad(x2)).cwiseAbs().maxCoeff() < 1e-14);
  CHECK(t1.grad(x1).cwiseAbs().maxCoeff() > 1e-3);
}

namespace {
// Direct-loop references, independent of im2col.
MatrixXd naive_conv(const MatrixXd& x, const MatrixXd& w, const nn::Conv2dShape& s) {
  const int oh = nn::conv2d_output_size(s.height, s.kernel, s.stride, s.padding);
  const int ow = nn::conv2d_output_size(s.width, s.kernel, s.stride, s.padding);
  MatrixXd y = MatrixXd::Zero(s.out_channels * oh * ow, x.cols());
  for (Eigen::Index b = 0; b < x.cols(); ++b)
    for (int o = 0; o < s.out_channels; ++o)
      for (int oy = 0; oy < oh; ++oy)
        for (int ox = 0; ox < ow; ++ox)
          for (int c = 0; c < s.in_channels; ++c)
            for (int ky = 0; ky < s.kernel; ++ky)
              for (int kx = 0; kx < s.kernel; ++kx) {
                const int iy = oy * s.stride - s.padding + ky, ix = ox * s.stride - s.padding + kx;
                if (iy < 0 || iy >= s.height || ix < 0 || ix >= s.width) continue;
                y((o * oh + oy) * ow + ox, b) +=
                    w(o, (c * s.kernel + ky) * s.kernel + kx) * x((c * s.height + iy) * s.width + ix, b);
              }
  return y;
}
MatrixXd naive_conv_transpose(const MatrixXd& x, const MatrixXd& w, const nn::Conv2dShape& s) {
  const int oh = nn::conv_transpose2d_output_size(s.height, s.kernel, s.stride, s.padding, s.output_padding);
  const int ow = nn::conv_transpose2d_output_size(s.width, s.kernel, s.stride, s.padding, s.output_padding);
  MatrixXd y = MatrixXd::Zero(s.out_channels * oh * ow, x.cols());
  for (Eigen::Index b = 0; b < x.cols(); ++b)
    for (int ci = 0; ci < s.in_channels; ++ci)
      for (int iy = 0; iy < s.height; ++iy)
        for (int ix = 0; ix < s.width; ++ix)
          for (int co = 0; co < s.out_channels; ++co)
            for (int ky = 0; ky < s.kernel; ++ky)
              for (int kx = 0; kx < s.kernel; ++kx) {
                const int yy = iy * s.stride - s.padding + ky, xx = ix * s.stride - s.padding + kx;
                if (yy < 0 || yy >= oh || xx < 0 || xx >= ow) continue;
                y((co * oh + yy) * ow + xx, b) +=
                    w(ci, (co * s.kernel + ky) * s.kernel + kx) * x((ci * s.height + iy) * s.width + ix, b);
              }
  return y;
}
}  // namespace

TEST_CASE("tape: 2-D convolution") {
  loca::Rng rng(25);
  const nn::Conv2dShape s{.in_channels = 2, .out_channels = 3, .height = 5, .width = 4, .kernel = 3, .stride = 2, .padding = 1};
  const MatrixXd x = random_matrix(2 * 5 * 4, 2, rng), w = random_matrix(3, 2 * 9, rng), b = random_matrix(3, 1, rng);
  nn::Tape<double> t;
  const auto y = t.conv2d(t.constant(x), t.constant(w), s);
  CHECK(t.value(y).rows() == 3 * 3 * 2);  // H' = 3, W' = 2
  CHECK((t.value(y) - naive_conv(x, w, s)).cwiseAbs().maxCoeff() < 1e-12);
  check_tape({x, w, b}, [&](nn::Tape<double>& tp, const std::vector<nn::Var>& v) {
    return tp.add_channel_bias(tp.conv2d(v[0], v[1], s), v[2], 3);
  }, "conv2d + channel bias");
  // bias value: channel c's pixels shift by b[c]
  const auto yb = t.add_channel_bias(y, t.constant(b), 3);
  CHECK(t.value(yb)(6, 1) == doctest::Approx(t.value(y)(6, 1) + b(1, 0)));
  const nn::Conv2dShape one{.in_channels = 1, .out_channels = 1, .height = 3, .width = 3, .kernel = 1};
  const auto id = t.conv2d(t.constant(x.topRows(9)), t.constant(MatrixXd::Constant(1, 1, 2.0)), one);
  CHECK(t.value(id).isApprox(2.0 * x.topRows(9)));
  CHECK_THROWS_AS(t.conv2d(t.constant(x), t.constant(w.leftCols(3)), s), loca::Error);
}

TEST_CASE("tape: 2-D transposed convolution, and its adjointness to conv2d") {
  loca::Rng rng(26);
  const nn::Conv2dShape s{.in_channels = 3, .out_channels = 2, .height = 3, .width = 2, .kernel = 3, .stride = 2,
                          .padding = 1, .output_padding = 1};
  const MatrixXd x = random_matrix(3 * 3 * 2, 2, rng), w = random_matrix(3, 2 * 9, rng);
  nn::Tape<double> t;
  const auto y = t.conv_transpose2d(t.constant(x), t.constant(w), s);
  CHECK(t.value(y).rows() == 2 * 6 * 4);  // H' = (3-1)2 - 2 + 3 + 1 = 6, W' = 4
  CHECK((t.value(y) - naive_conv_transpose(x, w, s)).cwiseAbs().maxCoeff() < 1e-12);
  check_tape({x, w}, [&](nn::Tape<double>& tp, const std::vector<nn::Var>& v) { return tp.conv_transpose2d(v[0], v[1], s); },
             "conv_transpose2d");
  // <conv(a; W), c> == <a, conv_transpose(c; W)>: the transposed convolution is the adjoint
  const nn::Conv2dShape fwd{.in_channels = 2, .out_channels = 3, .height = 5, .width = 5, .kernel = 3, .stride = 2, .padding = 1};
  const nn::Conv2dShape adj{.in_channels = 3, .out_channels = 2, .height = 3, .width = 3, .kernel = 3, .stride = 2, .padding = 1};
  const MatrixXd a = random_matrix(2 * 25, 1, rng), c = random_matrix(3 * 9, 1, rng), wk = random_matrix(3, 2 * 9, rng);
  const auto ca = t.conv2d(t.constant(a), t.constant(wk), fwd);
  const auto tc = t.conv_transpose2d(t.constant(c), t.constant(wk), adj);
  CHECK(t.value(tc).rows() == 2 * 25);
  CHECK((t.value(ca).transpose() * c)(0, 0) == doctest::Approx((a.transpose() * t.value(tc))(0, 0)).epsilon(1e-12));
}

TEST_CASE("tape: unpadded convolutions (the copy loops of kernels 4, 5, 6 and of any other) against direct loops") {
  loca::Rng rng(32);
  for (const int k : {2, 3, 4, 5, 6})
    for (const int stride : {1, 2}) {
      CAPTURE(k);
      CAPTURE(stride);
      const nn::Conv2dShape c{.in_channels = 2, .out_channels = 3, .height = 9, .width = 8, .kernel = k, .stride = stride};
      const int oh = nn::conv2d_output_size(9, k, stride, 0), ow = nn::conv2d_output_size(8, k, stride, 0);
      const MatrixXd x = random_matrix(2 * 9 * 8, 2, rng), w = random_matrix(3, 2 * k * k, rng);
      nn::Tape<double> t;
      const auto y = t.conv2d(t.constant(x), t.constant(w), c);
      CHECK(t.value(y).rows() == 3 * oh * ow);
      CHECK((t.value(y) - naive_conv(x, w, c)).cwiseAbs().maxCoeff() < 1e-12);
      check_tape({x, w}, [&](nn::Tape<double>& tp, const std::vector<nn::Var>& v) { return tp.conv2d(v[0], v[1], c); },
                 "unpadded conv2d");
      const nn::Conv2dShape d{.in_channels = 3, .out_channels = 2, .height = 3, .width = 4, .kernel = k, .stride = stride,
                              .output_padding = stride - 1};
      const MatrixXd xt = random_matrix(3 * 3 * 4, 2, rng), wt = random_matrix(3, 2 * k * k, rng);
      const auto yt = t.conv_transpose2d(t.constant(xt), t.constant(wt), d);
      CHECK((t.value(yt) - naive_conv_transpose(xt, wt, d)).cwiseAbs().maxCoeff() < 1e-12);
      check_tape({xt, wt}, [&](nn::Tape<double>& tp, const std::vector<nn::Var>& v) {
        return tp.conv_transpose2d(v[0], v[1], d);
      }, "unpadded conv_transpose2d");
      // An input that feeds two convolutions: the first to back-propagate writes its gradient
      // (the buffer is not zeroed first), the second adds to it.
      const auto input_gradient = [&](bool transposed, bool twice) {
        nn::Tape<double> tp;
        const auto in = tp.input(transposed ? xt : x), wv = tp.constant(transposed ? wt : w);
        const auto conv = [&] { return transposed ? tp.conv_transpose2d(in, wv, d) : tp.conv2d(in, wv, c); };
        const auto once = conv();
        tp.backward(tp.sum(tp.square(twice ? tp.add(once, tp.scale(conv(), 0.5)) : once)));
        return MatrixXd(tp.grad(in));
      };
      for (const bool transposed : {false, true})
        CHECK((input_gradient(transposed, true) - 2.25 * input_gradient(transposed, false)).cwiseAbs().maxCoeff() < 1e-10);
      // One sample per chunk: the same values and gradients.
      const auto run = [&](Eigen::Index limit) {
        nn::Tape<double> tp;
        tp.set_conv_scratch_limit(limit);
        const auto in = tp.input(x), wv = tp.input(w), in2 = tp.input(xt), wv2 = tp.input(wt);
        const auto a = tp.conv2d(in, wv, c), b = tp.conv_transpose2d(in2, wv2, d);
        tp.backward(tp.add(tp.sum(tp.square(a)), tp.sum(tp.square(b))));
        return std::array<MatrixXd, 6>{MatrixXd(tp.value(a)), MatrixXd(tp.value(b)), tp.grad(in), tp.grad(wv), tp.grad(in2),
                                       tp.grad(wv2)};
      };
      const auto whole = run(Eigen::Index(1) << 22), chunked = run(1);
      for (std::size_t i = 0; i < whole.size(); ++i) CHECK((whole[i] - chunked[i]).cwiseAbs().maxCoeff() < 1e-12);
    }
}

TEST_CASE("tape: convolutions in chunks of samples give the same values and gradients") {
  loca::Rng rng(31);
  const nn::Conv2dShape c{.in_channels = 2, .out_channels = 3, .height = 6, .width = 5, .kernel = 3, .stride = 2, .padding = 1};
  const nn::Conv2dShape d{.in_channels = 3, .out_channels = 2, .height = 3, .width = 3, .kernel = 4, .stride = 2,
                          .padding = 1, .output_padding = 1};
  const MatrixXd x = random_matrix(2 * 30, 5, rng), w1 = random_matrix(3, 18, rng), w2 = random_matrix(3, 32, rng);
  auto run = [&](Eigen::Index limit) {
    nn::Tape<double> t;
    t.set_conv_scratch_limit(limit);
    const auto xv = t.input(x), a = t.input(w1), b = t.input(w2);
    const auto y = t.conv_transpose2d(t.tanh(t.conv2d(xv, a, c)), b, d);  // 3x3x3 -> 2x7x7
    t.backward(t.sum(t.square(y)));
    return std::array<MatrixXd, 4>{MatrixXd(t.value(y)), t.grad(xv), t.grad(a), t.grad(b)};
  };
  const auto whole = run(Eigen::Index(1) << 22), chunked = run(1);  // one chunk / one sample per chunk
  CHECK(whole[0].rows() == 2 * 49);
  for (std::size_t k = 0; k < 4; ++k) CHECK((whole[k] - chunked[k]).cwiseAbs().maxCoeff() < 1e-12);
}

TEST_CASE("tape modules: PyTorch initialisation of Linear, GruCell, Conv2d, ConvTranspose2d") {
  loca::Rng rng(27);
  nn::Parameters<double> store;
  const nn::Linear<double> lin(store, "lin", 50, 40, rng);
  const nn::GruCell<double> gru(store, "gru", 10, 25, rng);
  const nn::Conv2d<double> conv(store, "conv", {.in_channels = 4, .out_channels = 8, .height = 9, .width = 9, .kernel = 4}, rng);
  const nn::ConvTranspose2d<double> deconv(
      store, "deconv", {.in_channels = 8, .out_channels = 3, .height = 4, .width = 4, .kernel = 5, .stride = 2}, rng);
  auto bound_ok = [&](typename nn::Parameters<double>::Id id, double fan_in) {
    const double bound = 1.0 / std::sqrt(fan_in), m = store.value(id).cwiseAbs().maxCoeff();
    CHECK_MESSAGE(m <= bound, store.name(id));
    CHECK_MESSAGE(m > 0.8 * bound, store.name(id));
  };
  bound_ok(lin.weight(), 50);
  bound_ok(lin.bias(), 50);
  for (int i = 2; i < 6; ++i) bound_ok({i}, 25);  // GRU: 1/sqrt(hidden) everywhere
  bound_ok({6}, 4 * 16);
  bound_ok({8}, 3 * 25);  // ConvTranspose2d: fan_in from the weight's second dimension
  bound_ok({9}, 3 * 25);
  CHECK(store.value({8}).rows() == 8);
  CHECK(store.count() == 10);
  CHECK(deconv.output_height() == 11);
  CHECK(conv.output_width() == 6);
  (void)gru;
}

namespace {
// A GRU step in plain Eigen, written from PyTorch's documented equations.
MatrixXd gru_reference(const nn::Parameters<double>& p, int first_id, const MatrixXd& x, const MatrixXd& h) {
  const MatrixXd wih = p.value({first_id}), whh = p.value({first_id + 1});
  const Eigen::VectorXd bih = p.value({first_id + 2}), bhh = p.value({first_id + 3});
  const Eigen::Index H = h.rows();
  const MatrixXd gi = (wih * x).colwise() + bih, gh = (whh * h).colwise() + bhh;
  auto sig = [](const MatrixXd& m) { return MatrixXd((1.0 + (-m.array()).exp()).inverse()); };
  const MatrixXd r = sig(gi.topRows(H) + gh.topRows(H)), z = sig(gi.middleRows(H, H) + gh.middleRows(H, H));
  const MatrixXd n = (gi.bottomRows(H).array() + r.array() * gh.bottomRows(H).array()).tanh();
  return ((1.0 - z.array()) * n.array() + z.array() * h.array()).matrix();
}
}  // namespace

TEST_CASE("GRU unrolled over time: values and backpropagation through time") {
  loca::Rng rng(28);
  const int I = 3, H = 4, B = 2, T = 5;
  nn::Parameters<double> store;
  const nn::GruCell<double> gru(store, "gru", I, H, rng);
  std::vector<MatrixXd> xs;
  for (int k = 0; k < T; ++k) xs.push_back(random_matrix(I, B, rng, -2, 2));
  MatrixXd h0 = random_matrix(H, B, rng);
  std::vector<MatrixXd> weights;
  for (int k = 0; k < T; ++k) weights.push_back(random_matrix(H, B, rng));
  nn::Tape<double> tape;
  std::vector<nn::Var> x_vars;
  nn::Var h_var;
  // loss = sum_t sum(W_t .* h_t): every step's output reaches the loss
  auto run = [&](bool backward) {
    tape.clear();
    x_vars.clear();
    h_var = tape.input(h0);
    nn::Var h = h_var;
    nn::Var loss = tape.constant(MatrixXd::Zero(1, 1));
    for (int k = 0; k < T; ++k) {
      x_vars.push_back(tape.input(xs[static_cast<std::size_t>(k)]));
      h = gru(tape, store, x_vars.back(), h);
      loss = tape.add(loss, tape.sum(tape.mul(h, tape.constant(weights[static_cast<std::size_t>(k)]))));
    }
    if (backward) {
      store.zero_grad();
      tape.backward(loss);
    }
    return tape.value(loss)(0, 0);
  };
  // values against the reference
  {
    MatrixXd h = h0;
    double loss = 0;
    for (int k = 0; k < T; ++k) {
      h = gru_reference(store, 0, xs[static_cast<std::size_t>(k)], h);
      loss += h.cwiseProduct(weights[static_cast<std::size_t>(k)]).sum();
    }
    CHECK(run(false) == doctest::Approx(loss).epsilon(1e-12));
  }
  run(true);
  const Eigen::VectorXd dparams = store.gradients();
  const MatrixXd dh0 = tape.grad(h_var), dx0 = tape.grad(x_vars[0]), dx_last = tape.grad(x_vars.back());
  CHECK(dparams.cwiseAbs().maxCoeff() > 1e-3);
  check_fd(store.parameters(), dparams, [&] { return run(false); }, "GRU parameters (BPTT)");
  check_fd(Eigen::Map<Eigen::VectorXd>(h0.data(), h0.size()), Eigen::Map<const Eigen::VectorXd>(dh0.data(), dh0.size()),
           [&] { return run(false); }, "GRU initial state");
  check_fd(Eigen::Map<Eigen::VectorXd>(xs[0].data(), xs[0].size()), Eigen::Map<const Eigen::VectorXd>(dx0.data(), dx0.size()),
           [&] { return run(false); }, "GRU first input");
  check_fd(Eigen::Map<Eigen::VectorXd>(xs.back().data(), xs.back().size()),
           Eigen::Map<const Eigen::VectorXd>(dx_last.data(), dx_last.size()), [&] { return run(false); }, "GRU last input");
}

TEST_CASE("KL balancing and free nats") {
  loca::Rng rng(29);
  const MatrixXd post = random_matrix(6, 4, rng, -2, 2), prior = random_matrix(6, 4, rng, -2, 2);
  struct Result {
    double value;
    MatrixXd d_post, d_prior;
  };
  auto categorical = [&](const nn::KlOptions* o) {
    nn::Tape<double> t;
    const auto p = t.input(post), q = t.input(prior);
    const auto loss = o ? nn::kl_balanced_categorical(t, p, q, 3, *o) : t.mean(t.kl_categorical(p, q, 3));
    t.backward(loss);
    return Result{t.value(loss)(0, 0), t.grad(p), t.grad(q)};
  };
  const Result plain = categorical(nullptr);
  CHECK(plain.value > 0.05);
  SUBCASE("balance 0.8: same value, the prior gets 0.8 of the gradient, the posterior 0.2") {
    const nn::KlOptions o{.balance = 0.8, .free_nats = 0.0};
    const Result r = categorical(&o);
    CHECK(r.value == doctest::Approx(plain.value).epsilon(1e-12));
    CHECK((r.d_prior - 0.8 * plain.d_prior).cwiseAbs().maxCoeff() < 1e-12);
    CHECK((r.d_post - 0.2 * plain.d_post).cwiseAbs().maxCoeff() < 1e-12);
  }
  SUBCASE("balance 0.5: the plain KL") {
    const nn::KlOptions o{.balance = 0.5, .free_nats = 0.0};
    const Result r = categorical(&o);
    CHECK(r.value == doctest::Approx(plain.value).epsilon(1e-12));
    CHECK((r.d_prior - plain.d_prior).cwiseAbs().maxCoeff() < 1e-12);
    CHECK((r.d_post - plain.d_post).cwiseAbs().maxCoeff() < 1e-12);
  }
  SUBCASE("free nats above the KL: constant loss, no gradient") {
    const nn::KlOptions o{.balance = 0.8, .free_nats = 10.0};
    const Result r = categorical(&o);
    CHECK(r.value == doctest::Approx(10.0));
    CHECK(r.d_prior.cwiseAbs().maxCoeff() == 0.0);
    CHECK(r.d_post.cwiseAbs().maxCoeff() == 0.0);
  }
  SUBCASE("free nats per column (PlaNet): only columns above the floor get gradient") {
    nn::Tape<double> t;
    const auto per_column = t.value(t.kl_categorical(t.constant(post), t.constant(prior), 3));
    MatrixXd kl = per_column;
    std::vector<double> sorted(kl.data(), kl.data() + kl.size());
    std::sort(sorted.begin(), sorted.end());
    const double floor = 0.5 * (sorted[1] + sorted[2]);  // two columns below, two above
    const nn::KlOptions o{.balance = 0.5, .free_nats = floor, .free_average = false};
    const Result r = categorical(&o);
    double expected = 0;
    for (double k : sorted) expected += std::max(k, floor) / 4.0;
    CHECK(r.value == doctest::Approx(expected).epsilon(1e-12));
    for (Eigen::Index j = 0; j < 4; ++j) {
      const bool above = kl(0, j) >= floor;
      CHECK((r.d_prior.col(j).cwiseAbs().maxCoeff() > 0) == above);
      if (above) CHECK((r.d_prior.col(j) - plain.d_prior.col(j)).cwiseAbs().maxCoeff() < 1e-12);
    }
  }
  SUBCASE("Gaussian latents") {
    const MatrixXd m1 = random_matrix(3, 4, rng), s1 = random_matrix(3, 4, rng, 0.3, 2), m2 = random_matrix(3, 4, rng),
                   s2 = random_matrix(3, 4, rng, 0.3, 2);
    auto gaussian = [&](const nn::KlOptions* o) {
      nn::Tape<double> t;
      const auto a = t.input(m1), b = t.input(s1), c = t.input(m2), d = t.input(s2);
      const auto loss = o ? nn::kl_balanced_gaussian(t, a, b, c, d, *o) : t.mean(t.kl_diag_gaussian(a, b, c, d));
      t.backward(loss);
      return std::array<MatrixXd, 5>{MatrixXd::Constant(1, 1, t.value(loss)(0, 0)), t.grad(a), t.grad(b), t.grad(c), t.grad(d)};
    };
    const auto p = gaussian(nullptr);
    const nn::KlOptions o{.balance = 0.8, .free_nats = 0.0};
    const auto r = gaussian(&o);
    CHECK(r[0](0, 0) == doctest::Approx(p[0](0, 0)).epsilon(1e-12));
    CHECK((r[1] - 0.2 * p[1]).cwiseAbs().maxCoeff() < 1e-12);
    CHECK((r[2] - 0.2 * p[2]).cwiseAbs().maxCoeff() < 1e-12);
    CHECK((r[3] - 0.8 * p[3]).cwiseAbs().maxCoeff() < 1e-12);
    CHECK((r[4] - 0.8 * p[4]).cwiseAbs().maxCoeff() < 1e-12);
  }
}

TEST_CASE("tape MLP (DenseStack) agrees with the static Mlp; tape reuse; Parameters save/load") {
  using Net = nn::Mlp<double, nn::Tanh, 3, 5, 4, 2>;
  loca::Rng rng(30);
  Net net(rng);
  nn::Parameters<double> store;
  const nn::DenseStack<double> stack(store, "mlp", {3, 5, 4, 2}, nn::ActivationKind::tanh, rng);
  REQUIRE(store.parameters().size() == Net::num_parameters);
  store.parameters() = net.parameters();  // same layout: per layer, weight column-major then bias
  const MatrixXd x = random_matrix(3, 6, rng), target = random_matrix(2, 6, rng);
  Net::Workspace ws;
  MatrixXd g;
  nn::squared_error(net.forward(x, ws), target, g);
  net.backward(ws, g);
  nn::Tape<double> t;
  double first = 0;
  for (int rep = 0; rep < 2; ++rep) {  // the second pass reuses the cleared tape's buffers
    t.clear();
    const auto y = stack(t, store, t.constant(x));
    const auto loss = t.sum(t.squared_error(y, t.constant(target)));
    store.zero_grad();
    t.backward(loss);
    CHECK((t.value(y) - ws.output()).cwiseAbs().maxCoeff() < 1e-14);
    CHECK((store.gradients() - net.gradients()).cwiseAbs().maxCoeff() < 1e-14);
    if (rep == 0) first = t.value(loss)(0, 0);
    else CHECK(t.value(loss)(0, 0) == first);
  }
  // Adam and clipping work on the store like on the Mlp, whose gradients are the same
  nn::Adam<double> adam(store), adam_net(net);
  const double norm = store.gradients().norm();
  REQUIRE(norm > 0.1);  // so that clipping acts
  CHECK(nn::clip_grad_norm(0.1, store) == doctest::Approx(norm).epsilon(1e-14).scale(0));
  nn::clip_grad_norm(0.1, net);
  // PyTorch's coefficient max_norm / (norm + 1e-6)
  CHECK(store.gradients().norm() == doctest::Approx(0.1 * norm / (norm + 1e-6)).epsilon(1e-12).scale(0));
  CHECK((store.gradients() - net.gradients()).cwiseAbs().maxCoeff() < 1e-15);
  adam.step(store);
  adam_net.step(net);
  CHECK((store.parameters() - net.parameters()).cwiseAbs().maxCoeff() < 1e-15);
  std::stringstream ss;
  loca::save_state(ss, store, "store");
  nn::Parameters<double> other;
  const nn::DenseStack<double> stack2(other, "mlp", {3, 5, 4, 2}, nn::ActivationKind::tanh, rng);
  CHECK(other.parameters() != store.parameters());
  loca::load_state(ss, other, "store");
  CHECK(other.parameters() == store.parameters());
  nn::Parameters<double> wrong;
  const nn::DenseStack<double> stack3(wrong, "mlp", {3, 6, 4, 2}, nn::ActivationKind::tanh, rng);
  std::stringstream ss2;
  loca::save_state(ss2, store, "store");
  CHECK_THROWS_AS(loca::load_state(ss2, wrong, "store"), loca::Error);
  (void)stack2;
  (void)stack3;
}
