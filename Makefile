# Convenience targets; the README's two commands (scripts/demo.sh, scripts/test.sh) need no make.
PY := .venv/bin/python
.PHONY: setup test demo bench bench-quick precision-accuracy package lint clean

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

package: setup
	$(PY) scripts/package.py

clean:
	rm -rf demo_out dist .pytest_cache
