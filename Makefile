# The two set-up commands (see README): `make demo` and `make test`.
# Each creates .venv when missing and installs cocarry with everything it needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.cocarry-installed
DEMO_OUT ?= results/demo
PYTEST_ARGS ?= -n 2

.PHONY: demo test lint venv system-deps bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# torch is pinned to the CPU build in pyproject.toml (an unpinned torch pulls CUDA).
	$(BIN)/python -m pip install -q -e ".[test,ray]"
	touch $(STAMP)

venv: $(STAMP)

# Xvfb and xdotool drive the GUI tests in a real (virtual) X display; ImageMagick's `import`
# takes their screenshots (tests/test_play_gui.py skips both window tests without any of the three).
# Chromium and its WebDriver run the browser tests of `cocarry serve` (tests/test_serve_browser.py,
# headless; skipped without them). ROS 1 (roscore, rospy and the message packages) runs the robot
# bridge's tests over real topics (tests/test_robot_ros.py; skipped without roscore).
system-deps:
	@if ! command -v Xvfb >/dev/null || ! command -v xdotool >/dev/null || ! command -v import >/dev/null \
		|| ! command -v chromium >/dev/null || ! command -v chromedriver >/dev/null || ! command -v roscore >/dev/null; then \
		if [ "$$(id -u)" = 0 ]; then apt-get update -qq && apt-get install -y -qq xvfb xdotool x11-utils imagemagick chromium chromium-driver \
			ros-core python3-rospy python3-geometry-msgs python3-sensor-msgs python3-std-msgs >/dev/null; \
		else echo "note: install xvfb, xdotool, imagemagick, chromium, chromium-driver and ros-core python3-rospy python3-geometry-msgs python3-sensor-msgs python3-std-msgs (Debian) to run the GUI, browser and ROS tests"; fi; \
	fi

demo: venv
	$(BIN)/cocarry reproduce --out $(DEMO_OUT)

# Style (ruff), types (mypy, configured in pyproject.toml) and the layer contract
# (import-linter, [tool.importlinter] in pyproject.toml); each must report zero findings.
lint: venv
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/mypy
	$(BIN)/lint-imports

test: venv system-deps lint
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: venv
	$(BIN)/python benchmarks/bench_sim.py

clean:
	rm -rf $(VENV) results .pytest_cache
