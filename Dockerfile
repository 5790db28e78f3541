# The cluster image: this repository on a slim Debian Python, set up by its own
# scripts/bootstrap.sh, as KubeRay and Ray's cluster launcher run it (`ray`, bash and the
# project's .venv on PATH; user ray, uid 1000, as in Ray's own images).
#
# Tag: umvs:<version>-<flavour>
#   <version>  pyproject.toml's [project] version
#   <flavour>  cpu or gpu, the FLAVOUR build arg; the build fails if the torch it
#              installed is not that build
#
#   docker build -t umvs:0.1.0-cpu .
#   docker build --build-arg FLAVOUR=gpu --build-arg TORCH_INDEX_URL=<CUDA wheel index> -t umvs:0.1.0-gpu .
#
# The CUDA switch is the bootstrap's TORCH_INDEX_URL: PyTorch's wheel index for a CUDA
# version (pytorch.org's install selector names it). Its default here is PyTorch's CPU
# index, because a plain PyPI torch on Linux x86-64 is a CUDA build. torch's CUDA wheels
# carry the CUDA runtime; a GPU node needs only the NVIDIA driver and container toolkit.

ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

# Passed to scripts/bootstrap.sh; empty means the bootstrap's default (TORCH_SPEC: its
# torch pin, PYTHON: python3).
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_SPEC=
ARG PYTHON=
ARG VENV=/home/ray/umvs/.venv
ARG FLAVOUR=cpu

RUN case "$FLAVOUR" in cpu|gpu) ;; *) echo "FLAVOUR is cpu or gpu, not '$FLAVOUR'" >&2; exit 1 ;; esac

# libusb: open3d's import needs it (the bootstrap checks for it; installing it takes root).
# libgl1, libegl1, libx11-6: open3d's module links against them, headless or not.
# wget: KubeRay's default readiness and liveness probes call it.
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
        libusb-1.0-0 libgl1 libegl1 libx11-6 wget ca-certificates \
    && rm -rf /var/lib/apt/lists/*

# KubeRay starts Ray with `bash -lc`, and Debian's /etc/profile resets PATH for a login
# shell; the profile.d snippet puts the .venv back in front.
RUN useradd --create-home --uid 1000 --gid users --shell /bin/bash ray \
    && printf 'export PATH="%s/bin:$PATH"\n' "$VENV" > /etc/profile.d/umvs-venv.sh

USER ray
WORKDIR /home/ray/umvs
COPY --chown=ray:users . .

RUN VENV="$VENV" PYTHON="$PYTHON" TORCH_SPEC="$TORCH_SPEC" TORCH_INDEX_URL="$TORCH_INDEX_URL" PIP_NO_CACHE_DIR=1 \
        bash scripts/bootstrap.sh \
    && "$VENV/bin/python" -c 'import sys, torch; cuda = torch.version.cuda; sys.exit(None if (cuda is None) == (sys.argv[1] == "cpu") else f"FLAVOUR={sys.argv[1]}, but torch {torch.__version__} is built with CUDA {cuda}: set TORCH_INDEX_URL to match")' "$FLAVOUR"

ENV PATH="${VENV}/bin:${PATH}" \
    VIRTUAL_ENV="${VENV}"

CMD ["bash"]
