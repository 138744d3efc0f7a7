# Sourced by the scripts: where vpd keeps what it builds and installs outside the clone, so a fresh
# clone on the same machine reuses the cargo target directory and the Python venv.
VPD_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VPD_CACHE="${VPD_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/vpd}"
export VPD_CACHE
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$VPD_CACHE/target}"
# The venv is keyed by the requirements file, so a change of packages builds a new one.
VPD_REQ_HASH="$(sha256sum "$VPD_ROOT/requirements.txt" | cut -c1-12)"
export VPD_VENV="${VPD_VENV:-$VPD_CACHE/venv-$VPD_REQ_HASH}"
VPD_PY="$VPD_VENV/bin/python"
# ONNX Runtime's shared library comes from the onnxruntime wheel in the venv (its capi/ folder).
if [ -z "${ORT_DYLIB_PATH:-}" ] && [ -d "$VPD_VENV" ]; then
  ORT_DYLIB_PATH="$(ls "$VPD_VENV"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so* 2>/dev/null | head -n1)"
  [ -n "$ORT_DYLIB_PATH" ] && export ORT_DYLIB_PATH
fi
export VPD_BIN="$CARGO_TARGET_DIR/release/vpd"
# A busy second core makes spinning thread pools several times slower.
export OMP_WAIT_POLICY=PASSIVE
