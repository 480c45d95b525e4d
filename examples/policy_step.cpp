// One safe control step from C++, without Python: an `abnet export --format aoti` package
// run by libtorch's AOTInductor loader, a trained policy's or a safety filter's.
//
//   abnet export --checkpoint runs/ab10 --format aoti --out ab10-aoti.pt2
//   python examples/build_policy_step.py            # g++ against the installed torch
//   ./examples/policy_step ab10-aoti.pt2 30 14 0 2 -- 5
//
//   abnet export --filter robot2d --format aoti --out filter-aoti.pt2
//   ./examples/policy_step filter-aoti.pt2 30 14 0 2 -- 0 1
//
// Arguments: the package, the state's n numbers, "--", then the goal's g numbers for a policy
// or the nominal control's q numbers for a filter (raw units). The package's metadata gives
// its kind (abnet.kind: policy or filter), the dtype it was exported with and the sizes. It
// runs the step 2,000 times at batch 1 and prints the control u, the feasibility flag and the
// latency percentiles of a call.

#include <torch/csrc/inductor/aoti_package/model_package_loader.h>
#include <torch/torch.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <string>
#include <vector>

int main(int argc, char** argv) {
  if (argc < 4) {
    std::fprintf(stderr, "usage: %s PACKAGE STATE... -- GOAL...\n", argv[0]);
    return 2;
  }
  std::vector<double> state, second;  // second: the goal (policy) or u_nom (filter)
  bool in_second = false;
  for (int i = 2; i < argc; ++i) {
    if (std::string(argv[i]) == "--") {
      in_second = true;
      continue;
    }
    (in_second ? second : state).push_back(std::strtod(argv[i], nullptr));
  }
  if (state.empty() || second.empty()) {
    std::fprintf(stderr, "give the state's numbers, then --, then the goal's (a policy) or "
                 "the nominal control's (a filter)\n");
    return 2;
  }
  torch::set_num_threads(1);
  torch::inductor::AOTIModelPackageLoader package(argv[1]);
  const auto meta = package.get_metadata();
  const auto found = meta.find("abnet.dtype");
  if (found == meta.end() || (found->second != "float64" && found->second != "float32")) {
    std::fprintf(stderr, "%s has no abnet.dtype metadata: not written by abnet export\n",
                 argv[1]);
    return 2;
  }
  const auto dtype = found->second == "float64" ? torch::kFloat64 : torch::kFloat32;
  const auto kind = meta.find("abnet.kind");  // (packages before safety filters: policies)
  const bool filter = kind != meta.end() && kind->second == "filter";
  const std::string second_key = filter ? "abnet.control_dim" : "abnet.goal_dim";
  if (meta.find("abnet.state_dim") == meta.end() || meta.find(second_key) == meta.end()) {
    std::fprintf(stderr, "%s has no abnet.state_dim / %s metadata\n", argv[1],
                 second_key.c_str());
    return 2;
  }
  if (std::to_string(state.size()) != meta.at("abnet.state_dim") ||
      std::to_string(second.size()) != meta.at(second_key)) {
    std::fprintf(stderr, "this %s takes %s state and %s %s numbers\n",
                 filter ? "filter" : "policy", meta.at("abnet.state_dim").c_str(),
                 meta.at(second_key).c_str(), filter ? "nominal control" : "goal");
    return 2;
  }
  const auto as_row = [dtype](const std::vector<double>& values) {
    return torch::tensor(values, torch::kFloat64).to(dtype).reshape({1, -1});
  };
  // (state, goal) or (x, u_nom)
  const std::vector<torch::Tensor> inputs = {as_row(state), as_row(second)};
  std::vector<torch::Tensor> outputs = package.run(inputs);  // u (1, q), feasible (1,)
  const int calls = 2000;
  std::vector<double> micros(calls);
  for (int i = 0; i < calls; ++i) {
    const auto start = std::chrono::steady_clock::now();
    outputs = package.run(inputs);
    const auto stop = std::chrono::steady_clock::now();
    micros[i] = std::chrono::duration<double, std::micro>(stop - start).count();
  }
  std::sort(micros.begin(), micros.end());
  const torch::Tensor u = outputs[0].to(torch::kFloat64).reshape({-1});
  std::printf("u");
  for (int64_t j = 0; j < u.size(0); ++j) {
    std::printf(" %.17g", u[j].item<double>());
  }
  std::printf("\nfeasible %d\n", outputs[1].item<bool>() ? 1 : 0);
  std::printf("latency over %d calls: p50 %.1f us | p90 %.1f us | p99 %.1f us\n", calls,
              micros[calls / 2], micros[calls * 9 / 10], micros[calls * 99 / 100]);
  return 0;
}
