#!/usr/bin/env bash
# A non-editable install works on its own: build guardrl into a fresh venv with
# `pip install .` (no source tree on the path), then run `guardrl demo` from an empty
# folder, which finds the demo artifacts as package data. Usage:
#   scripts/check_wheel_install.sh [VENV_DIR]      (default: a temporary folder)
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="${1:-$(mktemp -d)}"
py="${PY:-python3.11}"
command -v "$py" >/dev/null || py=python3
"$py" -m venv "$work/venv"
"$work/venv/bin/python" -m pip install -q --upgrade pip
"$work/venv/bin/python" -m pip install -q torch==2.13.0
"$work/venv/bin/python" -m pip install -q -c "$repo/constraints.txt" "$repo"
mkdir -p "$work/elsewhere"
cd "$work/elsewhere"
"$work/venv/bin/python" - <<'PY'
import guardrl, pathlib
where = pathlib.Path(guardrl.__file__).resolve()
assert "site-packages" in where.parts, f"guardrl imported from {where}, not the installed wheel"
print(f"guardrl {guardrl.__version__} from {where.parent}")
PY
OMP_NUM_THREADS=2 "$work/venv/bin/guardrl" demo | tee "$work/demo.txt"
grep -q "guardrail" "$work/demo.txt"
echo "wheel install OK: $work"
