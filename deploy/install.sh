#!/usr/bin/env bash
# Install wmps-acq as a systemd service on a cell PC (run as root from a checkout).
#   deploy/install.sh [CONFIG.toml]
# Puts the software in /opt/wmps-acq (a venv), the configuration in
# /etc/wmps-acq/config.toml (kept if present), a system user `wmps-acq`, the
# receive-buffer limit in /etc/sysctl.d, the unit in /etc/systemd/system and the
# READMEs it names (Documentation=) in /usr/share/doc/wmps-acq; logs go to the journal
# (journalctl -u wmps-acq).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
src="$(dirname "$here")"
config="${1:-$here/liu2013.toml}"

# --user-group: the group wmps-acq (the unit's Group=, the config file's group) whatever
# /etc/login.defs says
id -u wmps-acq >/dev/null 2>&1 || useradd --system --user-group --no-create-home \
  --shell /usr/sbin/nologin --groups dialout wmps-acq
python3 -m venv /opt/wmps-acq
/opt/wmps-acq/bin/pip install --quiet --upgrade "$src"
install -d -m 0755 /etc/wmps-acq
if [ ! -e /etc/wmps-acq/config.toml ]; then
  install -m 0640 -g wmps-acq "$config" /etc/wmps-acq/config.toml
fi
/opt/wmps-acq/bin/wmps-acq check-config /etc/wmps-acq/config.toml
install -m 0644 "$here/sysctl.d/60-wmps-acq.conf" /etc/sysctl.d/60-wmps-acq.conf
sysctl --quiet --load=/etc/sysctl.d/60-wmps-acq.conf   # the UDP receive buffer's limit, now
install -D -m 0644 "$src/README.md" /usr/share/doc/wmps-acq/README.md
install -D -m 0644 "$here/README.md" /usr/share/doc/wmps-acq/deploy.md
install -m 0644 "$here/wmps-acq.service" /etc/systemd/system/wmps-acq.service
systemctl daemon-reload
systemctl enable --now wmps-acq.service
systemctl --no-pager status wmps-acq.service || true
