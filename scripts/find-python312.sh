#!/usr/bin/env bash
# Print the path of a working Python 3.12 interpreter, or fail with a clear message.
# The pyenv shim `python3.12` fails unless PYENV_VERSION is set, so look for the interpreter itself.
set -u

works() { [[ -x "$1" ]] && "$1" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 12))' 2>/dev/null; }

candidates=()
[[ -n "${DYNOSLAM_PYTHON:-}" ]] && candidates+=("$DYNOSLAM_PYTHON")
if command -v pyenv >/dev/null 2>&1; then
  for p in "$(pyenv root)"/versions/3.12.*/bin/python3.12; do candidates+=("$p"); done
fi
for p in "$HOME"/.pyenv/versions/3.12.*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do
  candidates+=("$p")
done
if command -v python3.12 >/dev/null 2>&1; then candidates+=("$(command -v python3.12)"); fi

for p in "${candidates[@]}"; do
  if works "$p"; then echo "$p"; exit 0; fi
done
echo "error: no working Python 3.12 found (the ROS 2 Jazzy wheels are cp312 only)." >&2
echo "       Install Python 3.12 or point DYNOSLAM_PYTHON at its interpreter." >&2
exit 1
