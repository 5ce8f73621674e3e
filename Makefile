# flexcart: the two commands of the README are `make demo` and `make test`.
# Both set up first (idempotent: a warm set-up takes seconds).
SHELL := /bin/bash
.DEFAULT_GOAL := help
# Network hygiene: DDS discovery stays on loopback for everything started from here.
export ROS_AUTOMATIC_DISCOVERY_RANGE := LOCALHOST

.PHONY: help setup demo test bench clean

help:
	@echo "make demo   set up if needed, then run the closed-loop demo"
	@echo "make test   set up if needed, then run the whole pytest suite"
	@echo "make setup  only the set-up (.venv, pinned wheels, colcon build)"
	@echo "make bench  run the benchmarks under bench/"

setup:
	@bash scripts/setup.sh

demo: setup
	@tools/flexcart demo

test: setup
	@bash scripts/run_tests.sh

bench: setup
	@bash scripts/run_bench.sh

clean:
	rm -rf .venv ros2_ws/build ros2_ws/install ros2_ws/log ros2_ws/.stamp-build .cache
