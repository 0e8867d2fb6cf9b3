# Shared by scripts/test and scripts/demo: create .venv with Python >= 3.11 if missing and
# (re)install the project when pyproject.toml changed since the last install.
ensure_venv() {
    local extras="${1:-}"
    local py="${PYTHON:-python3}"
    if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
        echo "error: need Python >= 3.11 as '$py' (set PYTHON=...)" >&2
        return 1
    fi
    if [ ! -x .venv/bin/python ]; then
        echo "setup: creating .venv with $("$py" --version)" >&2
        "$py" -m venv .venv
    fi
    local stamp=".venv/.installed-${extras:-base}"
    if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
        echo "setup: installing the project into .venv${extras:+ with [$extras]}" >&2
        .venv/bin/python -m pip install -q --disable-pip-version-check --upgrade pip
        .venv/bin/python -m pip install -q --disable-pip-version-check -e ".${extras:+[$extras]}"
        touch "$stamp"
    fi
}
