"""What the benchmarks in ``bench/`` and the tests in ``tests/`` share, as one package.

- ``gpytorch_models``: the GPyTorch LMC SVGP, HOT-GP's residual model as the reference
  builds it (the oracle for the Rust implementation, the speed baseline of
  ``bench/gpytorch_bench.py`` and the GP of the skilled user's model in
  ``bench/quality/gpytorch_skilled.py``), with a plain numpy reference of its predictive;
- ``metrics``: the held-out quality metrics of ``bench/quality/compare.py`` (Gaussian NLL,
  coverage, the optimistic shift and its nulls, the conditional slope);
- ``reacher_reward``: Reacher-v5's exact reward as a function of the predicted next state
  (``bench/quality/reward_oracle.py``).

Installed editable by ``requirements-dev.txt`` (``-e ./bench``), like ``hotgp`` itself;
the scripts in ``bench/`` stay scripts and import from here.
"""
