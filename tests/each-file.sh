#!/usr/bin/env bash
# Each test file alone, in a fresh pytest process of its own: what a file needs it must set up
# itself, whatever else runs. Its tests run in a random order, as in `make test`, of a seed
# printed beside the file's name (`pytest --randomly-seed=N FILE` replays it).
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
    seed=$(od -An -N4 -tu4 /dev/urandom | tr -d ' ')
    echo "== [$i/$total] $file (seed $seed)"
    "$PYTHON" -m pytest -q -p no:cacheprovider --randomly-seed="$seed" "$@" "$file"
    rc=$?
    # 5: nothing collected (every test deselected or skipped at collection) is no failure
    if [ "$rc" != 0 ] && [ "$rc" != 5 ]; then
        failed+=("$file (exit $rc, seed $seed)")
    fi
done
if [ ${#failed[@]} -gt 0 ]; then
    echo "== ${#failed[@]} of $total files failed alone:"
    printf '   %s\n' "${failed[@]}"
    exit 1
fi
echo "== all $total files passed alone"
