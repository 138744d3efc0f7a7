# Sourced by the scripts: where vpd keeps what it builds and installs outside the clone, so a fresh
# clone on the same machine reuses the cargo target directory and the Python venv.
VPD_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
export VPD_ROOT   # vpd finds the shipped model there from any working directory
VPD_CACHE="${VPD_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/vpd}"
export VPD_CACHE
if [ -z "${CARGO_TARGET_DIR:-}" ]; then
  CARGO_TARGET_DIR="$VPD_CACHE/target"
  # A linked git worktree gets its own target directory, seeded with hard links from the main one:
  # the uplifted `vpd` binary would otherwise be one file shared by every checkout.
  _gd="$(git -C "$VPD_ROOT" rev-parse --absolute-git-dir 2>/dev/null || true)"
  _cd="$(cd "$VPD_ROOT" && realpath "$(git rev-parse --git-common-dir 2>/dev/null || echo .git)" 2>/dev/null || true)"
  if [ -n "$_gd" ] && [ "$_gd" != "$_cd" ]; then
    CARGO_TARGET_DIR="$VPD_CACHE/target-$(basename "$VPD_ROOT")"
    if [ ! -d "$CARGO_TARGET_DIR" ] && [ -d "$VPD_CACHE/target/release" ]; then
      cp -al "$VPD_CACHE/target" "$CARGO_TARGET_DIR" && find "$CARGO_TARGET_DIR" -name .cargo-lock -delete
    fi
  fi
  unset _gd _cd
fi
export CARGO_TARGET_DIR
# The venv is keyed by the requirements file, so a change of packages builds a new one.
VPD_REQ_HASH="$(sha256sum "$VPD_ROOT/requirements.txt" | cut -c1-12)"
export VPD_VENV="${VPD_VENV:-$VPD_CACHE/venv-$VPD_REQ_HASH}"
VPD_PY="$VPD_VENV/bin/python"
# The training venv (scripts/setup --training), keyed the same way by requirements-train.txt.
VPD_TRAIN_REQ_HASH="$(sha256sum "$VPD_ROOT/requirements-train.txt" | cut -c1-12)"
export VPD_TRAIN_VENV="${VPD_TRAIN_VENV:-$VPD_CACHE/venv-train-$VPD_TRAIN_REQ_HASH}"
# ONNX Runtime's shared library comes from the onnxruntime wheel in the venv (its capi/ folder).
if [ -z "${ORT_DYLIB_PATH:-}" ] && [ -d "$VPD_VENV" ]; then
  ORT_DYLIB_PATH="$(ls "$VPD_VENV"/lib/python3*/site-packages/onnxruntime/capi/libonnxruntime.so* 2>/dev/null | head -n1)"
  [ -n "$ORT_DYLIB_PATH" ] && export ORT_DYLIB_PATH
fi
export VPD_BIN="$CARGO_TARGET_DIR/release/vpd"
# cargo-fuzz, where scripts/setup installed it.
if [ -d "$VPD_CACHE/tools/bin" ]; then
  case ":$PATH:" in *":$VPD_CACHE/tools/bin:"*) ;; *) export PATH="$VPD_CACHE/tools/bin:$PATH" ;; esac
fi
# A busy second core makes spinning thread pools several times slower.
export OMP_WAIT_POLICY=PASSIVE
