# Sourced by the scripts before they `cd` to the repository: paths the user gives (in the named
# environment variables) are made absolute against the caller's working directory, so that
# `WORK=mine scripts/train_stage1_cpu.sh` writes ./mine, not <repo>/mine. Unset variables keep the
# script's own (repository-relative) defaults.
#   caller_paths VAR...
caller_paths() {
  local v val
  for v in "$@"; do
    val=${!v:-}
    if [ -n "$val" ] && [ "${val#/}" = "$val" ]; then
      printf -v "$v" '%s' "$PWD/$val"
      export "${v?}"
    fi
  done
}
