# warpshade's job service in a container: `warpshade serve` on port 8470, as a non-root user,
# with Warp's kernel cache warmed at build time (no kernel compiles at the first frame).
#
#   docker build -t warpshade .
#   docker run -p 8470:8470 -v /farm:/data -e WARPSHADE_TOKEN=... warpshade \
#       --db postgresql://render@db/farm --queue procrastinate
#   docker run -v /farm:/data --entrypoint warpshade warpshade \
#       worker --data /data --db postgresql://render@db/farm --queue procrastinate
#
# The install is the README's and CI's (scripts/test.sh) step for step, run in the image's
# WORKDIR: a venv in .venv, pip upgraded, the project installed with the service extra (what
# `serve` needs; CI adds -e and the test extra), `warpshade warmup`.
# tests/service/test_dockerfile.py fails when they drift apart; no container engine runs on the
# machines that build this project, so that test is what checks this file.
FROM python:3.11-slim

# The user the service runs as; it owns the install, the kernel cache and /data.
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin warpshade \
 && mkdir /opt/warpshade /data \
 && chown warpshade:warpshade /opt/warpshade /data

USER warpshade
WORKDIR /opt/warpshade
# Warp keeps compiled kernels under $WARP_CACHE_PATH/<warp version>. It is set explicitly so
# that the cache the build warms is the one `serve` and its workers read, whatever $HOME or
# $XDG_CACHE_HOME say at run time. pip keeps no download cache in the image.
ENV WARP_CACHE_PATH=/home/warpshade/.cache/warp \
    PATH=/opt/warpshade/.venv/bin:$PATH \
    PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1

COPY --chown=warpshade:warpshade pyproject.toml README.md ./
COPY --chown=warpshade:warpshade warpshade/ warpshade/
COPY --chown=warpshade:warpshade service/ service/
RUN python3 -m venv .venv \
 && .venv/bin/python -m pip install -q --upgrade pip \
 && .venv/bin/python -m pip install -q '.[service]' \
 && .venv/bin/warpshade warmup

VOLUME ["/data"]
EXPOSE 8470
# /healthz answers without the token; it fails when the API or its job store does not answer.
HEALTHCHECK --interval=30s --timeout=10s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8470/healthz', timeout=5).status != 200)"]
# A non-loopback --host needs WARPSHADE_TOKEN (serve refuses to start without it).
ENTRYPOINT ["warpshade", "serve", "--host", "0.0.0.0", "--port", "8470", "--data", "/data"]
