# roilqr-dist on the official Ray image (Ray 2.61.0, Python 3.11).
# Build from the repository root (the context must hold pyproject.toml and the packages):
#
#   docker build -f deploy/Dockerfile -t roilqr-dist:0.1.0 .
#
# Used by deploy/kuberay/*.yaml (head, workers and the RayJob submitter) and,
# optionally, as docker.image in deploy/cluster.yaml.  BuildKit reads
# deploy/Dockerfile.dockerignore, which keeps runs/, virtualenvs and .git out of
# the build context.
FROM rayproject/ray:2.61.0-py311

# Token authentication stays on in every container; the token itself comes at
# run time (RAY_AUTH_TOKEN from a Kubernetes Secret, or ~/.ray/auth_token).
# NUMBA_CACHE_DIR: where the compiled simulator kernels are cached (numba's own variable); the
# build fills it below, so no container compiles them again (a node whose CPU differs from the
# build machine's recompiles once, into the same directory).
ENV RAY_AUTH_MODE=token \
    RAY_USAGE_STATS_ENABLED=0 \
    NUMBA_CACHE_DIR=/home/ray/.cache/numba

# The image's Ray (2.61.0) already satisfies the package's ray[default] requirement,
# so pip adds only what is missing (numpy, scipy, pyarrow, numba) and leaves Ray alone.
COPY --chown=ray:users pyproject.toml README.md /tmp/roilqr-src/
COPY --chown=ray:users roilqr_dist /tmp/roilqr-src/roilqr_dist
COPY --chown=ray:users workers /tmp/roilqr-src/workers
COPY --chown=ray:users driver /tmp/roilqr-src/driver
RUN pip install --no-cache-dir /tmp/roilqr-src \
    && rm -rf /tmp/roilqr-src \
    && python -c "import ray, roilqr_dist, workers, driver.cli; assert ray.__version__ == '2.61.0', ray.__version__" \
    && roilqr --help > /dev/null \
    && python -c "from roilqr_dist.problems import prewarm; print('numba cache pre-warmed:', prewarm())"

WORKDIR /home/ray
