#!/usr/bin/env bash
# Set up the project's virtual environment (torch 2.13.0 CPU build first) and run a job in it.
#   ./run.sh demo   blurbench slam on the embedded demo scene with blur synthesized on the fly (no download)
#   ./run.sh test   run the test suite
#   ./run.sh setup  only create/refresh .venv
# Environment: VENV (default .venv), PYTHON (default python3), PYTEST_ARGS (extra pytest arguments),
#   TEST_WORKERS (pytest-xdist worker processes for `test`, default 2; 1 runs the suite in this process).
set -euo pipefail
cd "$(dirname "$0")"
VENV="${VENV:-.venv}"
PYTHON="${PYTHON:-python3}"

setup() {
  # the stamp covers what the install builds: metadata and the native kernels' build (setup.py, sources)
  local stamp="$VENV/.blurbench-installed" want
  want="$(cat pyproject.toml setup.py blurbench/native/*.cpp blurbench/native/*.inc blurbench/native/__init__.py \
          | sha256sum | cut -d' ' -f1)"
  if [[ -f "$stamp" && "$(cat "$stamp")" == "$want" ]]; then return 0; fi
  echo "setting up $VENV (torch 2.13.0 first, then blurbench with its test extras; its C++ kernels are compiled" \
       "here, once: about 2 minutes the first time)..." >&2
  [[ -x "$VENV/bin/python" ]] || "$PYTHON" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check torch==2.13.0 "setuptools>=68" wheel
  # no build isolation: the kernels are built against the torch just installed (see setup.py)
  "$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-build-isolation -e '.[test]'
  echo "$want" > "$stamp"
}

case "${1:-}" in
  setup) setup ;;
  demo)
    setup
    shift
    "$VENV/bin/blurbench" slam --seq demo --out out/slam-demo --resume "$@"
    ;;
  test)
    setup
    shift
    # Two worker processes, one torch thread each: most tests are small tensors and Python, so one process keeps
    # ~1.2 of two cores busy (measured: 824 s in one process, 532 s in two with one thread each, 570 s with two
    # threads each). Tests that need a thread count set it themselves.
    workers="${TEST_WORKERS:-2}"; par=()
    if [[ "$workers" -gt 1 ]]; then par=(-n "$workers"); export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"; fi
    # shellcheck disable=SC2086
    "$VENV/bin/python" -m pytest -q "${par[@]}" ${PYTEST_ARGS:-} "$@"
    ;;
  *) echo "usage: $0 demo|test|setup [extra arguments]" >&2; exit 2 ;;
esac
