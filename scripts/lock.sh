#!/usr/bin/env bash
# `make lock`: re-resolve every dependency to the newest version pyproject.toml allows, in a
# scratch environment (./.venv is not touched), run the test suite on that set, and only when
# it passes rewrite requirements.lock with the exact versions. Non-interactive; run it after
# adding or re-bounding a dependency in pyproject.toml, then commit requirements.lock.
#   scripts/lock.sh            resolve, test, write
#   scripts/lock.sh --no-test  resolve and write without the suite (then run `make test` yourself)
#   PYTEST_ARGS="-m 'not slow'" scripts/lock.sh   a subset of the suite
# The lock is per Python version and platform (named in its header); make it with the Python
# the README and the Dockerfile use (3.11 on Linux x86_64).
set -euo pipefail
cd "$(dirname "$0")/.."
RUN_TESTS=1
case "${1:-}" in
  "") ;;
  --no-test) RUN_TESTS=0 ;;
  *) echo "usage: scripts/lock.sh [--no-test]" >&2; exit 2 ;;
esac

SCRATCH=$(mktemp -d "${TMPDIR:-/tmp}/datagen-lock.XXXXXX")
trap 'rm -rf "$SCRATCH"' EXIT
echo "[lock] resolving in a scratch environment"
DATAGEN_VENV="$SCRATCH/venv" DATAGEN_LOCK=none bash scripts/setup.sh
"$SCRATCH/venv/bin/python" scripts/lockfile.py freeze "$SCRATCH/requirements.lock"

if [ "$RUN_TESTS" = "1" ]; then
  echo "[lock] running the test suite on the new versions (a fresh HOME, as in CI)"
  mkdir "$SCRATCH/home"
  if ! env HOME="$SCRATCH/home" bash -c "\"$SCRATCH/venv/bin/python\" -m pytest ${PYTEST_ARGS:-}"; then
    cp "$SCRATCH/requirements.lock" requirements.lock.failed
    echo "[lock] error: the suite failed on the new versions; requirements.lock is unchanged (the tried set is in requirements.lock.failed)" >&2
    exit 1
  fi
fi

if [ -f requirements.lock ]; then
  diff <(grep -v '^#' requirements.lock) <(grep -v '^#' "$SCRATCH/requirements.lock") \
    | grep '^[<>]' || true
fi
cp "$SCRATCH/requirements.lock" requirements.lock
rm -f requirements.lock.failed
echo "[lock] wrote requirements.lock; \`make setup\` brings ./.venv to it"
