#!/usr/bin/env bash
# Installs the ONNX Runtime library and the converted models into $SA6D_CACHE_DIR (not built yet).
set -euo pipefail
echo "setup: nothing to install yet"
