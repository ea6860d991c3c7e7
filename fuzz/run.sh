#!/bin/sh
# Long fuzzing runs: every atheris harness for SECONDS (default 600) each, a corpus per
# harness under fuzz/corpus/, crashes written to fuzz/crashes/.  Needs the fuzz extra:
#   pip install -e '.[fuzz]'        (atheris; Linux, CPython 3.11/3.12)
# Usage: fuzz/run.sh [SECONDS] [harness ...]      e.g. fuzz/run.sh 3600 natnet config
set -eu
cd "$(dirname "$0")/.."
SECONDS_EACH=${1:-600}
[ $# -gt 0 ] && shift
HARNESSES=${*:-natnet can config commands}
PY=${PYTHON:-.venv/bin/python}
mkdir -p fuzz/crashes
status=0
for h in $HARNESSES; do
    mkdir -p "fuzz/corpus/$h"
    echo "== $h for ${SECONDS_EACH} s"
    PYTHONPATH=. nice "$PY" "fuzz/fuzz_$h.py" "fuzz/corpus/$h" -max_total_time="$SECONDS_EACH" \
        -artifact_prefix="fuzz/crashes/$h-" -rss_limit_mb=2048 -timeout=10 || status=1
done
exit $status
