# Source me (bash/zsh) after `make venv` (and `make colcon`):  . ./env.sh
# Puts the venv on PATH and, on AMENT_PREFIX_PATH, the venv (the PyPI Jazzy wheels install
# their share/<pkg> and ament index there but set no AMENT_PREFIX_PATH) and the colcon
# install of cmm_ros (CMM_INSTALL, default ./install), so ament_index lookups and
# ROS-style tools find geometry_msgs, visualization_msgs... and cmm_ros.
_cmm_here="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)"
_cmm_install="${CMM_INSTALL:-$_cmm_here/install}"
_cmm_prefixes="$_cmm_here/.venv"
if [ -d "$_cmm_install/cmm_ros" ]; then
  _cmm_prefixes="$_cmm_install/cmm_ros:$_cmm_prefixes"
fi
export VIRTUAL_ENV="$_cmm_here/.venv"
export PATH="$_cmm_here/.venv/bin:$PATH"
export AMENT_PREFIX_PATH="$_cmm_prefixes${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
unset _cmm_here _cmm_install _cmm_prefixes
