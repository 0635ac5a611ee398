#!/usr/bin/env bash
# The three Optuna studies of benchmarks/walker-tuned (its README has the protocol), from a non-editable install of
# one commit, with logs and study storage outside the work tree (ROOT, default /root/t4-tune).
#
#   bash benchmarks/walker-tuned/run_studies.sh install COMMIT   # ROOT/src (git archive of COMMIT) and ROOT/venv
#   bash benchmarks/walker-tuned/run_studies.sh run              # resumable: run it again to continue
#   bash benchmarks/walker-tuned/run_studies.sh save             # ROOT/studies/*.log -> benchmarks/walker-tuned/studies/
#   bash benchmarks/walker-tuned/run_studies.sh restore          # the other way, on a new machine before run
#
# The confirmation runs (after the three studies), from an install of the one commit that defines their preset:
#
#   bash benchmarks/walker-tuned/run_studies.sh confirm-install COMMIT   # ROOT/confirm/src and ROOT/confirm/venv
#   bash benchmarks/walker-tuned/run_studies.sh confirm [ARGS]           # resumable; ARGS go to `experiments run`
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
ROOT="${T4_TUNE_ROOT:-/root/t4-tune}"
STUDIES=(sac_t4 sac sac_pql)

first_seed() {  # the --seed of study $1: 1, or for a study that goes on, the first seed its earlier starts did not use
    "$ROOT/venv/bin/python" - "$ROOT/studies/$1.log" "$1-Walker2d-v5" <<'EOF'
import sys
from pathlib import Path

from sb3_t4.experiments import tune

path, name = Path(sys.argv[1]), sys.argv[2]
if hasattr(tune, "worker_seeds") or not path.exists():  # an install that hands out fresh seeds by itself
    print(1)
else:  # one seed per trial the study holds, at least as many as its starts handed out
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study = optuna.load_study(study_name=name, storage=tune.open_storage(str(path)))
    print(1 + sum(tune.PLACEHOLDER not in trial.user_attrs for trial in study.get_trials(deepcopy=False)))
EOF
}

study_args() {  # the arguments every study shares, then the ones of study $1
    echo --env Walker2d-v5 --search-space trace --workers 2 --n-trials 24 --max-total-trials 24 --steps 50000 \
        --n-evaluations 5 --eval-episodes 5 --sampler tpe --pruner median --n-startup-trials 10 --seed "$(first_seed "$1")" \
        --storage "$ROOT/studies/$1.log" --study-name "$1-Walker2d-v5" --log-dir "$ROOT/logs" --progress-interval 300
    if [[ $1 != sac ]]; then echo --params chunk_length:8; fi
}

install_commit() {  # a git archive of commit $1 in $2/src and a non-editable install of it in $2/venv
    local commit=$1 dir=$2
    mkdir -p "$dir"
    rm -rf "$dir/src.new"
    mkdir "$dir/src.new"
    git -C "$REPO" archive --format=tar "$commit" | tar -x -C "$dir/src.new"
    git -C "$REPO" rev-parse "$commit" > "$dir/src.new/COMMIT"
    rm -rf "$dir/src" && mv "$dir/src.new" "$dir/src"
    [[ -x "$dir/venv/bin/python" ]] || python -m venv "$dir/venv"
    "$dir/venv/bin/pip" install -q torch==2.13.0
    "$dir/venv/bin/pip" install -q --force-reinstall --no-deps "$dir/src"
    "$dir/venv/bin/pip" install -q "$dir/src[zoo,mujoco,plots]"
    echo "installed $(cat "$dir/src/COMMIT") in $dir/venv"
}

main() {  # the whole file is read before anything runs, so an edit to it cannot reach a run in progress
case "${1:-}" in
install)
    install_commit "${2:?usage: run_studies.sh install COMMIT}" "$ROOT"
    ;;
confirm-install)
    install_commit "${2:?usage: run_studies.sh confirm-install COMMIT}" "$ROOT/confirm"
    ;;
confirm)
    [[ -x "$ROOT/confirm/venv/bin/python" ]] || { echo "no install in $ROOT/confirm: confirm-install COMMIT first" >&2; exit 2; }
    cd "$ROOT/confirm"
    echo "== $(date -u '+%F %T') UTC: confirmation ($(cat "$ROOT/confirm/src/COMMIT"))"
    "$ROOT/confirm/venv/bin/python" -m sb3_t4.experiments run --preset walker-tuned --n-jobs 2 \
        --log-dir "$ROOT/confirm/logs" --progress-interval 300 "${@:2}"
    ;;
run)
    [[ -x "$ROOT/venv/bin/python" ]] || { echo "no install in $ROOT: run_studies.sh install COMMIT first" >&2; exit 2; }
    mkdir -p "$ROOT/studies"
    cd "$ROOT"
    for study in "${STUDIES[@]}"; do
        echo "== $(date -u '+%F %T') UTC: $study ($(cat "$ROOT/src/COMMIT"))"
        # shellcheck disable=SC2046
        "$ROOT/venv/bin/python" -m sb3_t4.experiments tune --algo "$study" $(study_args "$study")
    done
    ;;
save)
    mkdir -p "$HERE/studies"
    cp "$ROOT"/studies/*.log "$HERE/studies/"
    ls -l "$HERE/studies"
    ;;
restore)
    mkdir -p "$ROOT/studies"
    for file in "$HERE"/studies/*.log; do
        target="$ROOT/studies/$(basename "$file")"
        if [[ -e $target ]] && [[ $(stat -c %s "$target") -ge $(stat -c %s "$file") ]]; then
            echo "kept $target: it is at least as long as $file"
        else
            cp "$file" "$target" && echo "restored $target"
        fi
    done
    ;;
*)
    echo "usage: run_studies.sh install COMMIT | run | save | restore | confirm-install COMMIT | confirm [ARGS]" >&2
    exit 2
    ;;
esac
}

main "$@"; exit $?  # one line: bash reads no further once main returns, even if the file changed
