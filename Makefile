# tca — the two commands a fresh machine needs: `make demo` and `make test`.
# Both install what is missing first (Debian libraries, the .venv with pinned packages).
PY      := .venv/bin/python
STAMP   := .venv/.installed
NATIVE  := router/_native.abi3.so
NATIVE_SRC := $(wildcard router/native/Cargo.* router/native/src/*.rs modules/rust/Cargo.toml modules/rust/src/*.rs)

.PHONY: demo test lint setup clean bench

setup: $(STAMP)

$(STAMP): requirements.lock pyproject.toml tools/setup.sh
	bash tools/setup.sh

# central's native session (Rust, router/native); without cargo central runs on zenoh-python
$(NATIVE): $(STAMP) $(NATIVE_SRC)
	$(PY) -m tca.tools.native

demo: $(STAMP) $(NATIVE)
	$(PY) -m tca.tools.demo

# ruff (the [tool.ruff] of pyproject.toml) and mypy over the installed layout (tools/typecheck.py)
lint: $(STAMP)
	.venv/bin/ruff check .
	$(PY) tools/typecheck.py

# lint first: a lint or type error fails make test before pytest starts
test: $(STAMP) $(NATIVE) lint
	$(PY) -m pytest -q -p no:cacheprovider; rc=$$?; if [ $$rc -eq 5 ]; then echo "no tests collected"; exit 1; fi; exit $$rc

bench: $(STAMP) $(NATIVE)
	.venv/bin/tca bench route --json
	.venv/bin/tca bench bb --json
	.venv/bin/tca bench tree --json
	.venv/bin/tca bench terrain --json

clean:
	rm -rf .venv .tca $(NATIVE)
