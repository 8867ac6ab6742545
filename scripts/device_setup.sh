# Sourced by the GPU scripts, run from the repo root: on the device machine, installs the
# mujoco wheels carried in .whl/ into /tmp/site (LOCAL=1: they are installed already, e.g. on
# this machine's venv) and puts them and the tree on PYTHONPATH. PYTHON: the interpreter
# (default python3), as $py.
py=${PYTHON:-python3}
if [ -z "$LOCAL" ]; then
  $py -m pip install -q --no-index --no-deps --no-cache-dir --upgrade \
    --target /tmp/site .whl/*.whl || exit 1
fi
export PYTHONPATH=/tmp/site:$PWD PYTHONUNBUFFERED=1
