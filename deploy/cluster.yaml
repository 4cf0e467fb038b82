# Ray cluster launcher config for roilqr-dist on AWS (`ray up deploy/cluster.yaml`).
# See deploy/README.md ("Cluster launcher") for the whole walk-through.
#
#   pip wheel --no-deps -w dist .            # build the wheel that file_mounts ships (run from the repo root)
#   ray up -y deploy/cluster.yaml            # create or update the cluster (ships your auth token)
#   ray dashboard deploy/cluster.yaml &      # SSH tunnel: the head's dashboard on http://127.0.0.1:8265
#   roilqr submit allen_cahn --address http://127.0.0.1:8265 --set N=128 --wait
#   ray down -y deploy/cluster.yaml          # tear it down
#
# Security:
#   * auth_mode: token -- every node runs with RAY_AUTH_MODE=token.  `ray up` ships
#     this machine's token (RAY_AUTH_TOKEN, else the file RAY_AUTH_TOKEN_PATH names,
#     else ~/.ray/auth_token, created if missing) to ~/.ray/auth_token on the head,
#     which passes it on to the workers.  Clients need the same token.
#   * The dashboard / Jobs API binds to 127.0.0.1 on the head: reach it through the
#     SSH tunnel of `ray dashboard`, never through an open port.  The security group
#     Ray creates opens SSH (22) and traffic between the cluster's own nodes only;
#     add nothing to provider.security_group.IpPermissions for 8265/6379/10001.
#
# Validated by tests/test_deploy.py against the ray-schema.json of the installed Ray.

cluster_name: roilqr

# Token authentication on every node (the default, spelled out).
auth_mode: token

# Worker nodes in addition to the head, over all worker types.
max_workers: 8

# Grow by at most upscaling_speed * (current nodes) per round.
upscaling_speed: 1.0

# A worker idle this many minutes is terminated.
idle_timeout_minutes: 5

provider:
    type: aws
    region: us-west-2
    availability_zone: us-west-2a,us-west-2b
    # Terminate, rather than stop, idle workers: a stopped node keeps its disk (and bill).
    cache_stopped_nodes: false

auth:
    ssh_user: ubuntu

# Every command runs inside this container on every node (Ray 2.61, Python 3.11).
# To skip the per-node pip install, push the image of deploy/Dockerfile and put it
# here instead (then setup_commands can be empty).
docker:
    image: rayproject/ray:2.61.0-py311
    container_name: ray_container
    pull_before_run: true
    run_options:
        - --ulimit nofile=65536:65536

available_node_types:
    # The head runs the GCS, the autoscaler, the dashboard and the driver -- no rollouts.
    ray.head.default:
        resources: {"CPU": 0}
        min_workers: 0
        max_workers: 0
        node_config:
            InstanceType: m5.large
            # `--output s3://...`: the driver runs here and writes the results with the head's
            # instance role.  Without this line Ray attaches its own ray-autoscaler-v1 profile
            # (AmazonEC2FullAccess + AmazonS3FullAccess); better a profile allowed only your
            # results bucket, plus what the autoscaler needs (deploy/README.md, "Results in an object store"):
            # IamInstanceProfile: {Arn: "arn:aws:iam::123456789012:instance-profile/roilqr-head"}
            BlockDeviceMappings:
                - DeviceName: /dev/sda1
                  Ebs:
                      VolumeSize: 100
                      VolumeType: gp3
    # Rollout workers: one rollout actor per CPU.
    ray.worker.cpu:
        resources: {"CPU": 8}
        min_workers: 0
        max_workers: 8
        node_config:
            InstanceType: c7i.2xlarge
            BlockDeviceMappings:
                - DeviceName: /dev/sda1
                  Ebs:
                      VolumeSize: 100
                      VolumeType: gp3
            # Spot workers: a lost node costs a rollout batch, which the driver re-runs.
            InstanceMarketOptions:
                MarketType: spot

head_node_type: ray.head.default

# REMOTE_PATH: LOCAL_PATH (relative to where you run `ray up`: the repo root).
# The wheel built by `pip wheel --no-deps -w dist .` goes to every node.
file_mounts: {
    "~/roilqr-dist": "./dist",
}

cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude: []
rsync_filter: []

initialization_commands: []

# Install roilqr-dist on every node (inside the container).  The image's Ray 2.61
# satisfies the package's ray[default] requirement, so pip leaves Ray alone and
# adds numpy/scipy/pyarrow/numba if missing.  Instead of the shipped wheel, from git:
#   pip install "roilqr-dist @ git+https://github.com/YOUR_ORG/roilqr-dist.git@v0.1.0"
# The last command compiles the simulator kernels once per node into numba's cache (next to the
# installed package, or NUMBA_CACHE_DIR if set), so that no run pays the compile cost.
setup_commands:
    - pip install --no-cache-dir ~/roilqr-dist/roilqr_dist-*.whl
    - roilqr --help > /dev/null
    - python -c "from roilqr_dist.problems import prewarm; prewarm()"

head_setup_commands:
    - pip install --no-cache-dir 'boto3>=1.26'   # the autoscaler launches EC2 workers

worker_setup_commands: []

# `ray stop` is fine here: these run on the cluster's own (dedicated) nodes, not on your machine.
head_start_ray_commands:
    - ray stop
    - >-
        ulimit -n 65536;
        RAY_AUTH_MODE=token RAY_USAGE_STATS_ENABLED=0
        ray start --head --port=6379 --object-manager-port=8076
        --autoscaling-config=~/ray_bootstrap_config.yaml
        --dashboard-host=127.0.0.1 --num-cpus=0 --disable-usage-stats

worker_start_ray_commands:
    - ray stop
    - >-
        ulimit -n 65536;
        RAY_AUTH_MODE=token RAY_USAGE_STATS_ENABLED=0
        ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
        --disable-usage-stats
