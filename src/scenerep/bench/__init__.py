"""Speed and memory benchmarks (`scenerep bench ...`): ratios measured in one run."""
