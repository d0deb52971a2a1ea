# zenrl: `make demo` trains the default experiment on the embedded stack; `make test` runs the
# whole suite. Both build .venv themselves.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.zenrl-installed
UPLOT_VERSION := 1.6.32
VENDOR := services/api/static/vendor
SEEDS ?= 0 1 2

.PHONY: demo test lint screenshot report record-runs chaos bench reproduce-cartpole reproduce-cartpole-appo reproduce-sonar reproduce-khepera reproduce-active-sensing reproduce-tetherball reproduce-mountain-car up clean vendor tools

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# torch first and pinned: 2.13.0 is the CPU wheel; anything looser may pull a CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev,ray,tensorboard]'
	touch $@

# The dashboard's chart library, from the npm registry at a pinned version (never a CDN).
$(VENDOR)/uPlot.iife.min.js:
	mkdir -p build/npm $(VENDOR)
	cd build/npm && npm install --silent --no-audit --no-fund --no-save uplot@$(UPLOT_VERSION)
	cp build/npm/node_modules/uplot/dist/uPlot.iife.min.js build/npm/node_modules/uplot/dist/uPlot.min.css $(VENDOR)/

vendor: $(VENDOR)/uPlot.iife.min.js

demo: $(STAMP) vendor
	$(VENV)/bin/zenrl train experiments/cartpole/ppo.toml --actors 2

up: $(STAMP) vendor
	$(VENV)/bin/zenrl up --actors 2

lint: $(STAMP)
	$(VENV)/bin/ruff check shared services studies tests bench
	$(VENV)/bin/ruff format --check shared services studies tests bench
	$(VENV)/bin/mypy

# Debian's packages the tests drive for real: docker-compose, podman, runc and catatonit (the
# compose stack in containers; runc is the runtime that works here, catatonit podman's
# `init: true`), debootstrap (their local base image), chromium (the dashboard in a browser),
# iproute2 and curl (the network-namespace hosts). A fresh machine has none of them; where they
# cannot be installed, their tests skip with the reason.
DEBIAN_TOOLS := docker-compose podman runc catatonit debootstrap chromium iproute2 curl
tools:
	@missing=$$(for p in $(DEBIAN_TOOLS); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	if [ -n "$$missing" ]; then \
	  if command -v apt-get >/dev/null 2>&1; then \
	    echo "installing Debian packages: $$missing"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing) \
	      >/dev/null 2>&1 || echo "note: could not install $$missing; their tests will skip"; \
	  else echo "note: no apt-get; the tests that need $$missing will skip"; fi; \
	fi

test: $(STAMP) vendor tools lint
	$(VENV)/bin/pytest -q

# The README's picture of the dashboard (docs/images/dashboard.png), taken by the browser test
# on a real stack; `make test` saves its own under build/screenshots/.
screenshot: $(STAMP) vendor tools
	ZENRL_SCREENSHOT=docs $(VENV)/bin/pytest -q tests/test_dashboard_browser.py

# The cross-task results table on report seeds (docs/results/README.md; studies/report.py) from
# the shipped files and the recorded runs in docs/results/report.toml; `record-runs` trains the
# recorded runs that are missing (minutes each), as `zenrl train EXPERIMENT --seed SEED`.
report: $(STAMP)
	$(VENV)/bin/zenrl report --json docs/results/report.json

record-runs: $(STAMP)
	$(PY) -m studies.record_runs

# The chaos suite, longer than `make test`'s one run of each scenario: bus fuzz, hostile
# messages, SIGKILL of every role, a stop with a frozen learner, poisoned requests; writes
# docs/reliability.md (about 4 min a round).
CHAOS_ROUNDS ?= 3
chaos: $(STAMP) vendor
	$(PY) -m tests.chaos.run --rounds $(CHAOS_ROUNDS) --out docs/reliability.md

reproduce-cartpole: $(STAMP) vendor
	$(PY) -m bench.reproduce_cartpole --seeds $(SEEDS)

# The asynchronous mode (APPO, V-trace) on the same task and seeds.
reproduce-cartpole-appo: $(STAMP) vendor
	$(PY) -m bench.reproduce_cartpole --seeds $(SEEDS) --experiment experiments/cartpole/appo.toml \
		--out bench/reproduce_cartpole_appo.json

# The thesis's protocol (Tables 3-4, Figs. 16-18) for the four sonar learners, in the paper's
# room, in random rooms, and with a person walking; docs/results/sonar_navigation.md reads it.
SONAR_EXPERIMENTS = $(foreach e,q q_teacher neural neural_teacher,--experiment experiments/sonar_nav/$(e).toml)
SONAR_OUT = docs/results/sonar_navigation
reproduce-sonar: $(STAMP)
	$(VENV)/bin/zenrl figures sonar_nav protocol $(SONAR_EXPERIMENTS) --tag paper --out $(SONAR_OUT) \
		--compare-thesis sonar_nav_q,sonar_nav_q_teacher
	$(VENV)/bin/zenrl figures sonar_nav protocol $(SONAR_EXPERIMENTS) --tag randomized \
		--set task_args.randomize=true --out $(SONAR_OUT)
	$(VENV)/bin/zenrl figures sonar_nav protocol $(SONAR_EXPERIMENTS) --tag person \
		--set task_args.moving_obstacle=true --out $(SONAR_OUT)

# The modular-RL paper on the foraging robot: Fig. 2, Table 3 (three runs per cell, plus more
# runs of ADP and RTQL-3 at T0 = 100 for the t-test), the 300-trial comparison, and the
# tilted arena; docs/results/khepera.md reads it. Figures: zenrl figures khepera --help.
KHEPERA_OUT = docs/results/khepera
reproduce-khepera: $(STAMP)
	$(VENV)/bin/zenrl figures khepera fig2 --runs 3 --tag fig2 --out $(KHEPERA_OUT)
	$(VENV)/bin/zenrl figures khepera regret --runs 3 --tag table3 --out $(KHEPERA_OUT)
	$(VENV)/bin/zenrl figures khepera regret --runs 5 --seed 100 --algorithms ADP,RTQL-3 \
		--t0-list 100 --tag table3_adp_rtql3 --out $(KHEPERA_OUT)
	$(VENV)/bin/zenrl figures khepera compare --tag level --out $(KHEPERA_OUT)
	$(VENV)/bin/zenrl figures khepera compare --set task_args.tilt_deg=1 --tag tilt --out $(KHEPERA_OUT)

# The active-sensing paper: the hand-tuned baselines' grid search, Fig. 3(a)(b) (LSPI learning,
# three seeds), Table 1's columns in the easy and the hard world, Fig. 3(c) (the opponent), what
# the learned policy looks at, and the oracle-triggered ceiling in the default world and with
# each of its two settings (frames per decision, kick noise) put back to the old values;
# docs/results/active_sensing.md reads it (11 min). The tables use the shipped
# policy, which `zenrl train experiments/active_sensing/lspi.toml` made (not rerun here: a bus
# run is not bit-reproducible).
ACTIVE_OUT = docs/results/active_sensing
ACTIVE_POLICIES = policies/active_sensing
THRESHOLDS = threshold=0.3,0.6,0.9,1.2,1.6,2.0
KICK3 = 'world={kick_direction_noise_deg=3.0}'
ACTIVE_LEARNED = $(ACTIVE_POLICIES)/active_sensing_lspi_seed0.msgpack
ACTIVE_TABLE1 = checkpoint:$(ACTIVE_LEARNED),$\
checkpoint:$(ACTIVE_POLICIES)/pointing_tuned.msgpack,$\
checkpoint:$(ACTIVE_POLICIES)/panning_tuned.msgpack,ball
reproduce-active-sensing: $(STAMP)
	$(VENV)/bin/zenrl tune --task active_sensing --policy pointing --grid $(THRESHOLDS) \
		--episodes 200 --out $(ACTIVE_POLICIES)/pointing_tuned.msgpack
	$(VENV)/bin/zenrl tune --task active_sensing --policy panning --grid $(THRESHOLDS) \
		--episodes 200 --out $(ACTIVE_POLICIES)/panning_tuned.msgpack
	$(VENV)/bin/zenrl figures active_sensing fig3 --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing fig3 --seed 1 --tag fig3_seed1 --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing fig3 --seed 2 --tag fig3_seed2 --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing table1 --tag easy \
		--policies $(ACTIVE_TABLE1) --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing table1 --hard --tag hard \
		--policies $(ACTIVE_TABLE1) --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing table1 --episodes 300 --tag easy300 \
		--policies $(ACTIVE_TABLE1) --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing table1 --hard --episodes 300 --tag hard300 \
		--policies $(ACTIVE_TABLE1) --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing opponent --policy $(ACTIVE_LEARNED) --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing looks --policy checkpoint:$(ACTIVE_LEARNED) \
		--out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing ceiling --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing ceiling --error-deg 1.5 --tag oracle15 --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing ceiling --task-arg frames_per_decision=4 \
		--tag frames4 --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing ceiling --task-arg $(KICK3) --tag kick3 --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing ceiling --task-arg frames_per_decision=4 \
		--task-arg $(KICK3) --tag frames4_kick3 --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing ceiling --task-arg 'world={turn_bias=0.0}' \
		--tag turnbias0 --out $(ACTIVE_OUT)
	$(VENV)/bin/zenrl figures active_sensing looks --tag pointing \
		--policy checkpoint:$(ACTIVE_POLICIES)/pointing_tuned.msgpack --out $(ACTIVE_OUT)

# The tetherball paper: the analytical player's swing grid, Figs. 3-6 (REPS settings; two
# seeds for Fig. 3, one for the others, for time), Fig. 7 (single-player hit rates), Table I
# (25 matches) and a rally's frames;
# docs/results/tetherball.md reads it. Table I and the frames use the shipped policy, which
# `zenrl train experiments/tetherball/reps.toml` made (not rerun here: a bus run is not
# bit-reproducible).
TETHER_OUT = docs/results/tetherball
TETHER_LEARNED = policies/tetherball/tetherball_reps_seed0.msgpack
reproduce-tetherball: $(STAMP)
	$(VENV)/bin/zenrl tune --task tetherball --policy analytical --grid swing_speed=1.5,2,2.5,3 \
		--grid commit_s=0.15,0.25 --episodes 60 --objective success \
		--out policies/tetherball/analytical_tuned.msgpack
	$(VENV)/bin/zenrl figures tetherball fig3 --seeds 2 --out $(TETHER_OUT)
	$(VENV)/bin/zenrl figures tetherball fig4 --seeds 1 --out $(TETHER_OUT)
	$(VENV)/bin/zenrl figures tetherball fig5 --seeds 1 --out $(TETHER_OUT)
	$(VENV)/bin/zenrl figures tetherball fig6 --seeds 1 --out $(TETHER_OUT)
	$(VENV)/bin/zenrl figures tetherball fig7 --out $(TETHER_OUT)
	$(VENV)/bin/zenrl figures tetherball table1 --policy $(TETHER_LEARNED) --out $(TETHER_OUT)
	$(VENV)/bin/zenrl figures tetherball rally --policy $(TETHER_LEARNED) --stride 6 --out $(TETHER_OUT)

# The mountain-car task (docs/extending.md's worked example): LSPI on RBF features trained over
# the bus by `zenrl train` on a fresh embedded stack, its final policy shipped as
# policies/mountain_car/mountain_car_lspi_seed0.msgpack, then played against the energy-pumping
# controller and random on 200 episodes from seed 20,000 (seeds neither training nor the job's
# own evaluation used). A bus run is not bit-reproducible: a rerun makes a comparable policy.
MC_VAR = build/reproduce-mountain-car
MC_LEARNED = policies/mountain_car/mountain_car_lspi_seed0.msgpack
reproduce-mountain-car: $(STAMP) vendor
	rm -rf $(MC_VAR)
	mkdir -p $(MC_VAR)
	ZENRL_VAR_DIR=$(MC_VAR) $(VENV)/bin/zenrl train experiments/mountain_car/lspi.toml --seed 0 \
		--json > $(MC_VAR)/job.json
	mkdir -p $(dir $(MC_LEARNED))
	cp $(MC_VAR)/checkpoints/mountain_car_lspi-*/policy-final.msgpack $(MC_LEARNED)
	$(VENV)/bin/zenrl match --task mountain_car \
		--policies checkpoint:$(MC_LEARNED),energy_pumping,random --episodes 200 --seed 20000

bench: $(STAMP) vendor
	$(PY) -m pip install --quiet -e '.[dev,bench]'
	$(PY) -m bench.run

clean:
	rm -rf build var .pytest_cache .ruff_cache .mypy_cache
