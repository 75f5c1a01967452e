# Two commands do all the set-up: `make demo` and `make test` each create .venv on first use.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

# Keep DDS traffic on this machine unless the user already chose otherwise.
export ROS_AUTOMATIC_DISCOVERY_RANGE ?= LOCALHOST

.PHONY: demo preview calibrate example-videos test lint venv clean bench-accuracy bench-graph \
	bench-pose2sim bench-calibration bench-compressed bench-demo-loop bench-soak

venv: $(STAMP)

$(STAMP): requirements.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -qq -r requirements.txt
	touch $(STAMP)

demo: $(STAMP)
	$(PY) -m stereo_mocap.cli.demo $(ARGS)

preview: $(STAMP)
	$(PY) -m stereo_mocap.cli.preview $(ARGS)

calibrate: $(STAMP)
	$(PY) -m stereo_mocap.cli.calibrate $(ARGS)

example-videos: $(STAMP)
	$(PY) -m stereo_mocap.cli.example_videos $(ARGS)

lint: $(STAMP)
	$(PY) -m ruff check .

test: $(STAMP) lint
	$(PY) -m pytest

clean:
	rm -rf $(VENV) build install log runs

bench-accuracy: $(STAMP)
	$(PY) -m stereo_mocap.cli.bench_accuracy $(ARGS)

bench-graph: $(STAMP)
	$(PY) -m stereo_mocap.cli.bench_graph $(ARGS)

bench-pose2sim: $(STAMP)
	$(PY) -m stereo_mocap.cli.bench_pose2sim $(ARGS)

bench-calibration: $(STAMP)
	$(PY) -m stereo_mocap.cli.bench_calibration $(ARGS)

bench-compressed: $(STAMP)
	$(PY) -m stereo_mocap.cli.bench_compressed $(ARGS)

bench-demo-loop: $(STAMP)
	$(PY) -m stereo_mocap.cli.bench_demo_loop $(ARGS)

bench-soak: $(STAMP)
	$(PY) -m stereo_mocap.cli.bench_soak $(ARGS)
