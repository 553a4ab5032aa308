# prefmmt_jax: the commands a user runs. Everything goes through the package's own CLIs.
PYTHON ?= python3
QUICK ?= 0
SEEDS ?=
TASKS ?=
METHODS ?=
PRESET ?= tiny
PT_LABELS_URL ?= https://github.com/csmile-1006/PreferenceTransformer/archive/f71647bb075c8287e2f26aded78aa8f1ac176eb5.tar.gz

.PHONY: install install-test system-packages test reproduce-table1 datasets datasets-tiny fetch-labels bench bench-quick

install:
	$(PYTHON) -m pip install -c constraints/cpu.txt -e ".[test,envs,minari,tracking]"

# Everything the whole test suite needs: Debian's EGL (headless MuJoCo rendering) and chromium +
# chromedriver (the labelling tool's browser test) when run as root with apt, then the Python extras.
system-packages:
	@if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	  apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends \
	    libegl1 libegl-mesa0 libgl1-mesa-dri chromium chromium-driver; \
	else echo "not root with apt-get: install libegl1 libegl-mesa0 libgl1-mesa-dri chromium chromium-driver yourself"; fi

install-test: system-packages
	$(PYTHON) -m pip install -c constraints/cpu.txt -e ".[test,envs,minari,tracking,label-test]"

# Two workers, each test module on one of them: a module's compiled programs and fixtures are
# made once (MJX compiles take most of the run on a CPU). The 15 slowest are listed at the end.
test:
	$(PYTHON) -m pytest -q -n 2 --dist loadscope --durations=15 tests

# Table 1 of the paper. QUICK=1: the small CPU preset on the embedded default data.
reproduce-table1:
	$(PYTHON) -m prefmmt_jax.table1.cli $(if $(filter 1,$(QUICK)),--quick) \
	  $(if $(SEEDS),--seeds $(SEEDS)) $(if $(TASKS),--tasks $(TASKS)) $(if $(METHODS),--methods $(METHODS)) \
	  $(if $(D4RL_DIR),--d4rl_dir $(D4RL_DIR)) $(if $(LABELS_DIR),--labels_dir $(LABELS_DIR) --trust_pickle)

datasets:
	$(PYTHON) -m prefmmt_jax.generate.cli --preset $(PRESET) $(if $(MJX_IMPL),--mjx_impl $(MJX_IMPL))

datasets-tiny:
	$(PYTHON) -m prefmmt_jax.generate.cli --preset tiny

# PT's human labels (MIT) on a machine with internet, into human_labels/pt/.
fetch-labels:
	$(PYTHON) -m prefmmt_jax.labels_fetch --url $(PT_LABELS_URL) --out human_labels/pt

# GPU benchmarks (run on a GPU machine; numbers go to BENCHMARKS.md with card, command and date).
BENCHES = bench_reward_training bench_iql bench_mjx_envs bench_antmaze bench_sac bench_datasets bench_sharding bench_row_cost bench_concurrent_rewards bench_metaworld_eval
bench:
	for b in $(BENCHES); do $(PYTHON) experiments/$$b.py || exit 1; done

# The same scripts at toy sizes on the CPU (a smoke run, not a measurement).
bench-quick:
	for b in $(BENCHES); do $(PYTHON) experiments/$$b.py --quick || exit 1; done
