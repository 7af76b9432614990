# Two commands do everything on a fresh machine: `make demo` and `make test`.
# TORCH picks the torch build: the default is the CPU wheel (2.13.0); on a CUDA machine use
# `make setup TORCH=torch` (PyPI's Linux wheel of torch is a CUDA build).
PYTHON ?= python3
VENV ?= .venv
TORCH ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.genflow-installed

.PHONY: setup demo test bench assets clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "$(TORCH)"
	$(BIN)/python -m pip install --quiet -e ".[test,ray]"
	touch $(STAMP)

setup: $(STAMP)

demo: setup
	$(BIN)/genflow render examples/lmo/rgb/000003.png --meshes examples/lmo/models \
		--camera examples/lmo/camera.json --poses examples/lmo/poses_gt.csv --out out/demo/overlay_gt.png
	$(BIN)/genflow estimate examples/lmo/rgb --meshes examples/lmo/models --camera examples/lmo/camera.json \
		--detections examples/lmo/detections.json --depth examples/lmo/depth --out out/demo/estimated.csv --viz out/demo/estimate
	$(BIN)/genflow refine examples/lmo/rgb --meshes examples/lmo/models --camera examples/lmo/camera.json \
		--init examples/lmo/poses_init.csv --depth examples/lmo/depth --out out/demo/refined.csv --viz out/demo/refine
	@echo "demo: out/demo/overlay_gt.png (ground truth as contours); out/demo/estimated.csv and"
	@echo "      out/demo/estimate/*.png (poses estimated from the detections, RGB-D); out/demo/refined.csv and"
	@echo "      out/demo/refine/*.png (RGB-D refinement from noisy poses: before filled, after outlined)"

test: setup
	$(BIN)/python -m pytest -q

bench: setup
	$(BIN)/python benchmarks/table.py

# Real photographs, cut-out photos, material textures and household meshes for training (Debian packages, as root;
# into $GENFLOW_ASSETS or ~/.cache/genflow/assets). Training uses them when present; nothing else needs them.
assets: setup
	$(BIN)/python scripts/collect_assets.py

clean:
	rm -rf $(VENV) out .pytest_cache
