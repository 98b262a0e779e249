#!/usr/bin/env bash
# Build the CPU image (docker/Dockerfile) without Docker Hub and run it: `egomotion demo` and the image's own
# HEALTHCHECK inside it. What it needs: Debian's package mirror (for the tools and a bookworm base made with
# mmdebstrap) and a Python package index; podman, buildah and mmdebstrap are installed with apt-get when missing.
# Containers run with `buildah run --isolation chroot`, which works where `podman run` does not (cgroups v1/hybrid).
#
#   sudo scripts/build-images.sh [--tag TAG] [--remove-image] [--rebuild-base] [--checks-only] [--workdir DIR]
#
#   --tag TAG        the image to build (default localhost/egomotion:cpu)
#   --remove-image   remove the built image at the end (default: keep it); the base image is kept for the next run
#   --rebuild-base   make the Debian base again even if it exists
#   --checks-only    build nothing: run the checks on the image TAG as it is
#   --workdir DIR    scratch folder for the base's tarball and containers.conf (default /var/tmp/egomotion-images)
#
# Where pip gets things from, by default what this machine's pip uses (`pip config list`), overridable:
#   EGOMOTION_TORCH_WHEELS     a folder holding the CPU torch wheel (default: one of pip's find-links folders that
#                              holds torch-<pin>+cpu); mounted into the build, torch comes from there
#   EGOMOTION_TORCH_INDEX_URL  otherwise, the CPU torch index (default the Dockerfile's, the PyTorch CPU index)
#   EGOMOTION_PIP_INDEX_URL    the index of the other dependencies (default pip's index-url, else PyPI)
#   EGOMOTION_PIP_CERT         the CA bundle pip trusts (default pip's cert / PIP_CERT); mounted into the build
#   EGOMOTION_DEBIAN_MIRROR    the mirror mmdebstrap uses (default its own, deb.debian.org)
#
# Bounded: every step has a time limit (tools 20 min, base 20 min, build EGOMOTION_BUILD_TIMEOUT_S = 45 min, demo
# 10 min, health check 5 min: at most 100 min in all; what a run takes is in docs/deployment.md). Its working
# containers are removed on every exit, failure and interruption included.
# Exit status 0 when the image built and both checks passed; otherwise non-zero with a line saying what failed.
set -euo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
TAG="localhost/egomotion:cpu"
BASE="localhost/debian-py:bookworm"
WORKDIR="/var/tmp/egomotion-images"
REMOVE_IMAGE=0
REBUILD_BASE=0
CHECKS_ONLY=0
BUILD_TIMEOUT_S="${EGOMOTION_BUILD_TIMEOUT_S:-2700}"

usage() { sed -n '2,26p' "$0" | sed 's/^# \{0,1\}//'; }

while [ $# -gt 0 ]; do
    case "$1" in
        --tag) TAG="${2:?--tag needs a value}"; shift 2 ;;
        --remove-image) REMOVE_IMAGE=1; shift ;;
        --rebuild-base) REBUILD_BASE=1; shift ;;
        --checks-only) CHECKS_ONLY=1; shift ;;
        --workdir) WORKDIR="${2:?--workdir needs a value}"; shift 2 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "build-images: unknown option $1 (expected --tag TAG, --remove-image, --rebuild-base," \
                "--checks-only, --workdir DIR)" >&2; exit 2 ;;
    esac
done

START=$SECONDS
STEP_START=$SECONDS
CONTAINERS=()
SUMMARY=()
BUILD_ARGS=()
VOLUMES=()

say() { echo "build-images: $*"; }
fail() { echo "build-images: FAILED: $*" >&2; exit 1; }
step() { STEP_START=$SECONDS; echo; say "== $* =="; }
done_step() { local took=$((SECONDS - STEP_START)); SUMMARY+=("$1 ${took} s"); say "$1 in ${took} s"; }

# bounded LIMIT_S WHAT COMMAND...: the command with a time limit; a failure names WHAT and whether time ran out.
# It runs in the background and is waited for, so that an INT or TERM is handled at once (the trap stops it).
CHILD=""
bounded() {
    local limit="$1" what="$2" rc=0
    shift 2
    timeout --kill-after=30 "$limit" "$@" &
    CHILD=$!
    wait "$CHILD" || rc=$?
    CHILD=""
    if [ "$rc" -eq 124 ] || [ "$rc" -eq 137 ]; then
        fail "$what took longer than its limit of ${limit} s"
    elif [ "$rc" -ne 0 ]; then
        fail "$what exited with status $rc (its output is above)"
    fi
}

cleanup() {
    local rc=$?
    for name in "${CONTAINERS[@]}"; do
        buildah rm "$name" > /dev/null 2>&1 || echo "build-images: could not remove container $name" >&2
    done
    if [ "$REMOVE_IMAGE" -eq 1 ] && command -v buildah > /dev/null \
            && buildah inspect --type image "$TAG" > /dev/null 2>&1; then
        buildah rmi "$TAG" > /dev/null && say "removed image $TAG (--remove-image)"
    fi
    rm -f "$WORKDIR/root.tar"
    exit "$rc"
}
interrupted() {
    if [ -n "$CHILD" ]; then
        kill -TERM "$CHILD" 2> /dev/null || true  # timeout passes it on to the command
        wait "$CHILD" 2> /dev/null || true
    fi
    fail "interrupted"
}
trap cleanup EXIT
trap interrupted INT TERM

install_tools() {
    step "tools: podman, buildah, mmdebstrap"
    local missing=() tool
    for tool in podman buildah mmdebstrap; do
        command -v "$tool" > /dev/null || missing+=("$tool")
    done
    if [ "${#missing[@]}" -gt 0 ]; then
        [ "$(id -u)" -eq 0 ] && command -v apt-get > /dev/null \
            || fail "missing ${missing[*]}: install them (Debian: apt-get install podman buildah mmdebstrap) as root"
        say "installing ${missing[*]} with apt-get"
        bounded 600 "apt-get update" apt-get update -qq
        bounded 600 "apt-get install" env DEBIAN_FRONTEND=noninteractive \
            apt-get install -y -qq podman buildah mmdebstrap
    fi
    [ "$(id -u)" -eq 0 ] || fail "run as root: mmdebstrap's root mode and buildah's rootful storage need it"
    say "$(buildah --version); $(podman --version); mmdebstrap $(mmdebstrap --version | awk '{print $2}')"
    mkdir -p "$WORKDIR"
    # No default ulimits and cgroupfs: what buildah's containers need to start on a cgroups v1/hybrid host.
    printf '[containers]\ndefault_ulimits = []\n\n[engine]\ncgroup_manager = "cgroupfs"\n' \
        > "$WORKDIR/containers.conf"
    export CONTAINERS_CONF="$WORKDIR/containers.conf"
    done_step "tools ready"
}

# Debian bookworm (its python3 is 3.11, as the image wants) with python3-venv and ca-certificates.
make_base() {
    step "base image $BASE"
    if [ "$REBUILD_BASE" -eq 0 ] && buildah inspect --type image "$BASE" > /dev/null 2>&1; then
        say "reusing $BASE (--rebuild-base makes it again)"
        done_step "base reused"
        return
    fi
    local mirror=() old_base
    if [ -n "${EGOMOTION_DEBIAN_MIRROR:-}" ]; then mirror=("$EGOMOTION_DEBIAN_MIRROR"); fi
    say "mmdebstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates bookworm ${mirror[*]}"
    bounded 900 "mmdebstrap" mmdebstrap --quiet --variant=minbase \
        --include=python3,python3-venv,python3-pip,ca-certificates bookworm "$WORKDIR/root.tar" "${mirror[@]}"
    old_base="$(buildah images --quiet --no-trunc "$BASE" 2> /dev/null || true)"
    bounded 300 "podman import" podman import --quiet "$WORKDIR/root.tar" "$BASE" > /dev/null
    rm -f "$WORKDIR/root.tar"
    # the base it replaces, untagged now, goes unless an image still builds on it
    if [ -n "$old_base" ]; then buildah rmi "$old_base" > /dev/null 2>&1 || true; fi
    done_step "base made"
}

host_pip() { python3 -m pip config get "global.$1" 2> /dev/null || true; }
dockerfile_arg() { sed -n "s/^ARG $1=//p" "$REPO/docker/Dockerfile" | head -n 1; }

# Fills BUILD_ARGS and VOLUMES: the base, and pip's sources as this machine's pip has them (or as overridden).
choose_sources() {
    step "pip sources"
    local torch_pin wheels="${EGOMOTION_TORCH_WHEELS:-}" folder wheel index cert
    torch_pin="$(sed -n 's/^ *"torch==\([^"]*\)".*/\1/p' "$REPO/pyproject.toml" | head -n 1)"
    [ -n "$torch_pin" ] || fail "no torch==VERSION pin in $REPO/pyproject.toml"
    BUILD_ARGS=(--build-arg "PYTHON_IMAGE=$BASE" --build-arg "TORCH_VERSION=$torch_pin")

    if [ -z "$wheels" ]; then
        for folder in ${PIP_FIND_LINKS:-} $(host_pip find-links); do
            if compgen -G "$folder/torch-${torch_pin}+cpu-cp311-*.whl" > /dev/null; then wheels="$folder"; break; fi
        done
    fi
    if [ -n "$wheels" ]; then
        wheel="$(compgen -G "$wheels/torch-${torch_pin}+cpu-cp311-*.whl" | head -n 1)" \
            || fail "EGOMOTION_TORCH_WHEELS=$wheels holds no torch-${torch_pin}+cpu-cp311-*.whl"
        VOLUMES+=(-v "$wheels:/wheels:ro")
        BUILD_ARGS+=(--build-arg "TORCH_FIND_LINKS=/wheels")
        say "torch: $(basename "$wheel") from $wheels"
    else
        if [ -n "${EGOMOTION_TORCH_INDEX_URL:-}" ]; then
            BUILD_ARGS+=(--build-arg "TORCH_INDEX_URL=$EGOMOTION_TORCH_INDEX_URL")
        fi
        say "torch: torch==$torch_pin from ${EGOMOTION_TORCH_INDEX_URL:-$(dockerfile_arg TORCH_INDEX_URL)}"
    fi

    index="${EGOMOTION_PIP_INDEX_URL:-${PIP_INDEX_URL:-$(host_pip index-url)}}"
    if [ -n "$index" ]; then BUILD_ARGS+=(--build-arg "PIP_INDEX_URL=$index"); fi
    say "other dependencies: from ${index:-$(dockerfile_arg PIP_INDEX_URL)}"

    cert="${EGOMOTION_PIP_CERT:-${PIP_CERT:-$(host_pip cert)}}"
    if [ -n "$cert" ]; then
        [ -f "$cert" ] || fail "the CA bundle $cert (EGOMOTION_PIP_CERT, PIP_CERT or pip's cert) is not a file"
        VOLUMES+=(-v "$cert:/run/build-ca/ca.pem:ro")
        BUILD_ARGS+=(--build-arg "PIP_CERT=/run/build-ca/ca.pem")
        say "pip trusts $cert (mounted into the build, not copied into the image)"
    fi
    done_step "pip sources chosen"
}

build_image() {
    step "build $TAG from docker/Dockerfile"
    local size
    # --format docker keeps HEALTHCHECK (the OCI format has none); --force-rm removes the build's containers on failure
    bounded "$BUILD_TIMEOUT_S" "buildah bud" buildah bud --isolation chroot --network host --format docker \
        --force-rm --layers=false -f "$REPO/docker/Dockerfile" -t "$TAG" "${BUILD_ARGS[@]}" "${VOLUMES[@]}" "$REPO"
    size="$(buildah images --format '{{.Size}}' "$TAG" | head -n 1)"
    say "built $TAG ($size)"
    done_step "built ($size)"
}

# A working container of the image, named in $container and removed at exit (set here, not in a subshell).
new_container() {
    container="egomotion-check-$$-$1"
    buildah from --quiet --name "$container" "$TAG" > /dev/null || fail "buildah from $TAG"
    CONTAINERS+=("$container")
}

run_demo() {
    step "egomotion demo inside $TAG"
    new_container demo
    bounded 600 "egomotion demo in the image" buildah run --isolation chroot --network host "$container" -- sh -c '
        set -eu
        echo "user $(id -u):$(id -g), python $(python -c "import sys, torch; print(sys.version.split()[0],
            \"torch\", torch.__version__, \"cuda\", torch.version.cuda)")"
        egomotion demo --out /tmp/demo --quiet
        for f in poses.txt metrics.json trajectory.png; do
            test -s "/tmp/demo/$f" || { echo "demo wrote no /tmp/demo/$f" >&2; exit 1; }
        done
        python -c "import json; m = json.load(open(\"/tmp/demo/metrics.json\")); print(\"metrics.json:\",
            \"t_rel_percent\", round(m[\"t_rel_percent\"], 2), \"ate_rmse_m\", round(m[\"ate_rmse_m\"], 3))"'
    done_step "egomotion demo passed"
}

# image_field HEALTHCHECK|CMD: that exec form of the image's (docker-format) config, as one shell line.
image_field() {
    local config
    config="$(buildah inspect --type image "$TAG")" || return 1
    python3 -c 'import json, shlex, sys
config = json.loads(sys.stdin.read())["Docker"]["config"]
words = (config.get("Healthcheck") or {}).get("Test") if sys.argv[1] == "HEALTHCHECK" else config.get("Cmd")
if sys.argv[1] == "HEALTHCHECK":
    if not words or words[0] != "CMD":
        sys.exit(f"no exec-form HEALTHCHECK in the image: {words}")
    words = words[1:]
if not words:
    sys.exit(f"no {sys.argv[1]} in the image")
print(shlex.join(words))' "$1" <<< "$config"
}

free_port() { python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'; }

# The image's own HEALTHCHECK command, as an engine runs it, against the image's default command (egomotion serve):
# unhealthy before the server is up, healthy once it serves; then the worker check against its embedded worker.
run_healthcheck() {
    step "health check inside $TAG"
    local healthcheck serve
    healthcheck="$(image_field HEALTHCHECK)" || fail "no usable HEALTHCHECK in $TAG (built with --format docker?)"
    serve="$(image_field CMD)" || fail "no CMD in $TAG"
    say "HEALTHCHECK: $healthcheck; CMD: $serve"
    new_container health
    # chroot isolation shares the host's network: free ports, the embedded router on loopback only
    bounded 300 "the health check in the image" buildah run --isolation chroot --network host "$container" -- \
        env HEALTHCHECK="$healthcheck" SERVE="$serve" EGOMOTION_PORT="$(free_port)" ZENOH_PORT="$(free_port)" \
        EGOMOTION_HOST=127.0.0.1 EGOMOTION_API_KEYS=build-images-check sh -c '
        set -eu
        if $HEALTHCHECK > /tmp/check.log 2>&1; then echo "the health check passed with nothing serving" >&2; exit 1; fi
        echo "with nothing serving, $HEALTHCHECK says: $(cat /tmp/check.log)"
        $SERVE --zenoh-listen "tcp/127.0.0.1:$ZENOH_PORT" > /tmp/serve.log 2>&1 &
        server=$!
        tries=1
        until $HEALTHCHECK > /tmp/check.log 2>&1; do
            if [ "$tries" -ge 60 ] || ! kill -0 "$server" 2> /dev/null; then
                echo "$HEALTHCHECK never passed: $(cat /tmp/check.log); the server said:" >&2
                tail -n 30 /tmp/serve.log >&2
                kill "$server" 2> /dev/null || true
                exit 1
            fi
            tries=$((tries + 1))
            sleep 2
        done
        echo "with $SERVE running, $HEALTHCHECK says: $(cat /tmp/check.log) (try $tries, 2 s apart)"
        worker=$(EGOMOTION_ZENOH_CONNECT="tcp/127.0.0.1:$ZENOH_PORT" egomotion-healthcheck worker 2>&1) || {
            echo "egomotion-healthcheck worker failed: $worker" >&2; kill "$server"; exit 1; }
        echo "egomotion-healthcheck worker (its embedded worker) says: $worker"
        kill -TERM "$server"
        status=0
        { wait "$server"; } 2> /dev/null || status=$?
        echo "$SERVE stopped on SIGTERM (status $status)"'
    done_step "health checks passed"
}

install_tools
if [ "$CHECKS_ONLY" -eq 1 ]; then
    buildah inspect --type image "$TAG" > /dev/null 2>&1 || fail "--checks-only: there is no image $TAG"
    say "--checks-only: checking $TAG as it is"
else
    make_base
    choose_sources
    build_image
fi
run_demo
run_healthcheck

echo
say "OK in $((SECONDS - START)) s: $(IFS=','; echo "${SUMMARY[*]}" | sed 's/,/, /g')"
if [ "$REMOVE_IMAGE" -eq 0 ]; then say "image kept: $TAG (remove it with: buildah rmi $TAG)"; fi
