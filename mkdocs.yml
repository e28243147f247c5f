# The documentation site: `pip install -e '.[docs]' && mkdocs serve` (or `mkdocs build --strict`,
# as CI does: a broken link, a missing page or a missing anchor fails the build).
site_name: mcem-jax
site_description: Monte Carlo EM and PoWER policy search for robot control, in JAX
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - User guide: guide.md
  - Python API: api.md
  - Your own problem: own_problem.md
  - Design decisions: design.md
  - Results:
      - Reproduction of the thesis: REPRODUCTION.md
      - "J*, the synthetic optimum": optimum.md
      - Synthetic tables: synthetic_results.md
      - Helicopter: helicopter.md
      - Helicopter tables: helicopter_results.md
      - RobBa: robba.md
      - RobBa tables: robba_results.md
      - Robust controllers: robustness.md
      - Generalized helicopter tables: generalized_results.md
      - RobBa transfer tables: robba_transfer_results.md
      - Robust LQR tables: robust_lqr_results.md
      - brax inverted pendulum: brax_results.md
      - "A cost as the reward: LQR": lqr_results.md
      - gymnasium environments: gymnasium_results.md
      - "MuJoCo locomotion: PoWER, MCEM, CMA-ES, ARS": locomotion_results.md
      - "ARS against brax's trainer": brax_ars_results.md
      - Comparison: comparison.md
      - Comparison tables: comparison_results.md
      - "The KL bound: defaults and trials": kl_bounds.md
      - "Ablations: where MCEM loses": ablations.md
      - Ablation tables: ablations_results.md
  - Benchmarks:
      - Benchmarks: benchmarks.md
      - Benchmark tables: bench_results.md
      - Formulations of the rollout loop: formulations.md
      - "Sweep against a loop": bench_sweep.md
      - The counter hash through dieharder: prng_battery.md
