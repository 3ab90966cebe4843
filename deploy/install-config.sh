# shellcheck shell=bash
# install.sh's config step: /etc/dancebox/config.toml as an upgrade should leave it.
# Sourced by install.sh once run() exists (every change goes through run, so --dry-run shows it).
# Uses install.sh's REPO and CONFIG_DIR. Entry point:
#     config_setup
#
# A config someone edited is never overwritten: the shipped one goes beside it as config.toml.dist.
# But a box installed by an earlier release and never edited holds that release's values (the
# engine's alpha and beta moved twice since the first); kept as it is, it would dance on them after
# every upgrade. deploy/config-shipped.sha256 lists the SHA-256 of every config.toml a release
# shipped: a file that matches one is an unedited earlier release's, and is replaced (kept beside
# as config.toml.old). A test holds the list to the git history of deploy/config.toml.

config_setup() {
    local shipped="$REPO/deploy/config.toml" current="$CONFIG_DIR/config.toml" sum
    if [ ! -e "$current" ]; then
        run install -D -m 0644 "$shipped" "$current"
        return
    fi
    if cmp -s "$shipped" "$current"; then
        echo "config: $current is this release's already"
        return
    fi
    sum=$(sha256sum < "$current")
    sum=${sum%% *}
    if grep -q "^$sum " "$REPO/deploy/config-shipped.sha256"; then
        run cp -p "$current" "$current.old"
        run install -D -m 0644 "$shipped" "$current"
        echo "config: $current was an earlier release's, never edited: replaced by this release's"
        echo "        (the earlier one is $current.old)"
    else
        run install -D -m 0644 "$shipped" "$current.dist"
        echo "config: $current was edited, so it is kept; this release's is beside it:"
        echo "        diff $current $current.dist"
    fi
}
