#!/usr/bin/env bash
# Add an experiment's finished runs from one or more databases to its committed bundle,
# docs/results/data/EXPERIMENT/, keeping the runs already in it (imported first; import skips a run
# it already has, by uuid), and regenerate the pages that read the bundles. Run from the repo root:
#
#   docs/results/scripts/export_bundle.sh chain-5.2 "--env Chain-v0" chain.db chain-0.05.db
#
# then commit docs/results/ and README.md. SKIP_PAGES=1 leaves the pages alone (several bundles in a
# row: regenerate once, after the last, with `pnoise claims --page docs/results --readme README.md`). A bundle holds finished runs only: a run still going
# is exported once it has finished (the next session's sweep skips what the bundle has, after
# `pnoise import docs/results/data/EXPERIMENT --db that.db`).
set -euo pipefail
experiment=$1
read -r -a filters <<<"$2"
shift 2
bundle=docs/results/data/$experiment
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
if [ -f "$bundle/manifest.json" ]; then
    pnoise import "$bundle" --db "$work/merged.db" >/dev/null
fi
index=0
for db in "$@"; do
    index=$((index + 1))
    pnoise export "$work/part$index" "${filters[@]}" --status finished --db "$db" >/dev/null
    pnoise import "$work/part$index" --db "$work/merged.db"
done
rm -rf "$bundle"
pnoise export "$bundle" "${filters[@]}" --status finished --db "$work/merged.db"
du -sh "$bundle"
if [ -z "${SKIP_PAGES:-}" ]; then
    pnoise claims --page docs/results --readme README.md
fi
