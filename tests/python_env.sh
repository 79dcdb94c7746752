# Sourced by tests/run_all.sh and demo.sh: a virtual environment under target/pyenv with the
# Python client installed (editable) with its sb3 and dev extras, activated.
pyenv_dir="target/pyenv"
if [ ! -x "$pyenv_dir/bin/python" ]; then
  python3 -m venv "$pyenv_dir"
fi
# shellcheck disable=SC1091
source "$pyenv_dir/bin/activate"
python -m pip install --quiet --upgrade pip
python -m pip install --quiet -e "clients/python[sb3,dev,zoo]"
