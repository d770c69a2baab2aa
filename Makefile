# Convenience targets; the README's two commands (scripts/demo.sh, scripts/test.sh) need no make.
PY := .venv/bin/python
.PHONY: setup test demo bench bench-quick precision-accuracy accuracy accuracy-quick package lint clean

setup:
	bash scripts/setup.sh

test:
	bash scripts/test.sh

demo:
	bash scripts/demo.sh demo_out

bench: setup
	. scripts/env.sh && $(PY) -m bench.run

bench-quick: setup
	. scripts/env.sh && $(PY) -m bench.run --quick

precision-accuracy: setup
	. scripts/env.sh && $(PY) -m bench.precision_accuracy

# the accuracy run: 24 realistic + 2 x 8 constant-error flights, two at a time (README's accuracy table)
accuracy: setup
	. scripts/env.sh && $(PY) -m bench.accuracy --jobs 2 --readme

accuracy-quick: setup
	. scripts/env.sh && $(PY) -m bench.accuracy --quick

package: setup
	$(PY) scripts/package.py

clean:
	rm -rf demo_out dist .pytest_cache
