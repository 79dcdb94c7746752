# Sourced by tests/run_all.sh and demo.sh: a virtual environment under target/pyenv with the
# Python client installed (editable, with the server binary) with its sb3 and dev extras,
# activated.
pyenv_dir="target/pyenv"
if [ ! -x "$pyenv_dir/bin/python" ]; then
  python3 -m venv "$pyenv_dir"
fi
# shellcheck disable=SC1091
source "$pyenv_dir/bin/activate"
python -m pip install --quiet --upgrade pip
# The distribution was called `stance` (built by setuptools) before it became `stance-rl`
# (same import name): drop the old one from environments made before.
rm -rf clients/python/src/stance.egg-info
if python -m pip show --quiet stance >/dev/null 2>&1; then
  python -m pip uninstall --quiet --yes stance
fi
# An editable install through maturin: the Python sources stay in place and the server
# binary is built (cargo, reusing target/) into the environment's bin/.
python -m pip install --quiet -e "clients/python[sb3,dev,zoo,video]"
