#!/usr/bin/env bash
# Each test file alone, in a fresh pytest process of its own: what a file needs it must set up
# itself, whatever else runs. Its tests run in a random order, as in `make test` (each run
# prints its seed: --randomly-seed=N replays it; -p no:randomly runs them in file order).
# Prints the files that failed and exits 1 if any did. Run by `make test-each`; arguments go
# to every pytest.
set -uo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-.venv/bin/python}
failed=()
files=$(find tests -name 'test_*.py' | sort)
total=$(echo "$files" | wc -l)
i=0
for file in $files; do
    i=$((i + 1))
    echo "== [$i/$total] $file"
    "$PYTHON" -m pytest -q -p no:cacheprovider "$@" "$file"
    rc=$?
    # 5: nothing collected (every test deselected or skipped at collection) is no failure
    if [ "$rc" != 0 ] && [ "$rc" != 5 ]; then
        failed+=("$file (exit $rc)")
    fi
done
if [ ${#failed[@]} -gt 0 ]; then
    echo "== ${#failed[@]} of $total files failed alone:"
    printf '   %s\n' "${failed[@]}"
    exit 1
fi
echo "== all $total files passed alone"
