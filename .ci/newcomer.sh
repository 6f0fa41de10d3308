#!/usr/bin/env bash
# The newcomer's path, as CI checks it: a fresh clone of this checkout, the README's two commands in its
# order, with the stock Debian interpreter (/usr/bin/python3, PEP 668) and a bare environment, then a second
# install that must install nothing. The tests run only a few files here: .ci/run runs the whole suite.
set -euo pipefail
src="$(cd "$(dirname "$0")/.." && pwd)"
if [ ! -x /usr/bin/python3 ]; then
  echo "newcomer check: skipped, no /usr/bin/python3 on this machine"; exit 0
fi
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
git clone -q "$src" "$work/clone"
cd "$work/clone"
bare() { env -i HOME="$HOME" PATH=/usr/sbin:/usr/bin:/sbin:/bin "$@"; }

echo "newcomer check: bash scripts/demo.sh with /usr/bin/python3 in a fresh clone"
bare bash scripts/demo.sh > demo.log 2>&1 || { tail -n 40 demo.log; echo "newcomer check: the demo failed"; exit 1; }
grep -E "^door-open: success|stopped cleanly" demo.log
grep -q "with /usr/bin/python3" demo.log || { echo "newcomer check: the demo did not create .venv with /usr/bin/python3"; exit 1; }

echo "newcomer check: bash scripts/test.sh (a few files) after the demo"
bare bash scripts/test.sh -p no:cacheprovider tests/proto tests/policy/test_config.py > test.log 2>&1 \
  || { tail -n 40 test.log; echo "newcomer check: scripts/test.sh failed"; exit 1; }
tail -n 1 test.log

second="$(bare bash scripts/install.sh)"
echo "$second"
case "$second" in
  "install: nothing to install into the project's virtual environment .venv"*) ;;
  *) echo "newcomer check: a second install.sh installed something"; exit 1 ;;
esac
echo "newcomer check: passed"
