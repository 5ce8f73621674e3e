# Sourced (bash) by tools/flexcart and scripts/setup.sh, with ROOT set to this checkout.
# A shell with another checkout's `flexcart env` sourced (FLEXCART_ENV names it): its path
# entries and its Fast DDS profile go, the user's own entries stay. Left in, PYTHONPATH (which
# Python reads before the venv's own paths) made this checkout's console script import the other
# checkout's flexcart_tools. (flexcart_tools.graph.rosenv.without_other_checkout does the same for
# the environments the tools build.)
if [ -n "${FLEXCART_ENV:-}" ] && [ "${FLEXCART_ENV%/}" != "$ROOT" ]; then
  _flexcart_other="${FLEXCART_ENV%/}/"
  _flexcart_strip() {
    local entry kept=() IFS=:
    for entry in $1; do
      case "$entry/" in
        "$_flexcart_other"*|/) ;;
        *) kept+=("$entry") ;;
      esac
    done
    printf '%s' "${kept[*]}"
  }
  for _flexcart_var in AMENT_PREFIX_PATH PYTHONPATH LD_LIBRARY_PATH PATH CMAKE_PREFIX_PATH; do
    if [ -n "${!_flexcart_var+x}" ]; then
      export "$_flexcart_var=$(_flexcart_strip "${!_flexcart_var}")"
    fi
  done
  for _flexcart_var in FASTRTPS_DEFAULT_PROFILES_FILE FASTDDS_DEFAULT_PROFILES_FILE; do
    case "${!_flexcart_var:-}" in "$_flexcart_other"*) unset "$_flexcart_var" ;; esac
  done
  unset FLEXCART_ENV _flexcart_other _flexcart_var
  unset -f _flexcart_strip
fi
