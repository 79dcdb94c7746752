# Sourced by tests/run_all.sh: a second virtual environment, target/rayenv, with the Python
# client and its `ray` extra (Ray, RLlib, Tune). It is separate from target/pyenv because RLlib
# pins its own gymnasium version; the client's main suite runs on the newest gymnasium there.
# Sets STANCE_RAY_PYTHON to its interpreter, or leaves it empty when Ray cannot be installed.
STANCE_RAY_PYTHON=""
rayenv_dir="target/rayenv"
if [ ! -x "$rayenv_dir/bin/python" ]; then
  python3 -m venv "$rayenv_dir"
fi
if "$rayenv_dir/bin/python" -m pip install --quiet --upgrade pip &&
  "$rayenv_dir/bin/python" -m pip install --quiet -e "clients/python[sb3,dev,ray]"; then
  STANCE_RAY_PYTHON="$rayenv_dir/bin/python"
fi
