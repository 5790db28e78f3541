# U-MVS on a Ray cluster started by the cluster launcher: a CPU head node plus worker
# nodes of 4 GPUs each (the paper trained on 4 RTX 2080Ti; one worker node is that set-up).
#
#   ray up   cluster/launcher/umvs-gpu.yaml        # run from the repository root
#   ray dashboard cluster/launcher/umvs-gpu.yaml   # SSH tunnel: head's 127.0.0.1:8265 -> here
#   umvs submit --address http://127.0.0.1:8265 -- python -m jobs.pipeline --config jobs/configs/mvsnet_dtu.yaml
#   ray down cluster/launcher/umvs-gpu.yaml
#
# The nodes are VMs that run the project's bootstrap themselves (setup_commands below),
# so the launcher needs no image; the Dockerfile's image is the KubeRay manifests'.
#
# Token authentication stays on (auth_mode: token): `ray up` ships this machine's token
# (~/.ray/auth_token, created if missing) to every node, so `umvs submit` from here works.
#
# Shared storage: checkpoints, flow caches and label sets go to the pipeline config's
# `out` (jobs/configs/mvsnet_dtu.yaml: /shared/umvs/...). Every node must see it: mount an
# NFS export (e.g. an EFS file system) at /shared with UMVS_SHARED below. Or give the
# pipeline an object store the nodes' IAM role can write as its out
# (--out s3://your-bucket/run: every output goes there).

cluster_name: umvs-gpu

# Ray's authentication mode on every node; `ray up` sets RAY_AUTH_MODE in the start commands.
auth_mode: token

# Workers beyond the head, over all worker types: 2 nodes = 8 GPUs.
max_workers: 2
upscaling_speed: 1.0
idle_timeout_minutes: 10

# The cloud: AWS as the example. For GCP or Azure change `type` (gcp, azure) and the
# region fields, and give each node type that cloud's machine in node_config
# (e.g. GCP: machineType n1-standard-48 with 4 guestAccelerators of type nvidia-tesla-t4).
# For machines you already have, use `type: local` with head_ip and worker_ips:
#   provider:
#     type: local
#     head_ip: HEAD_IP
#     worker_ips: [WORKER_IP_1, WORKER_IP_2]
provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: true

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    # The head runs the GCS, the dashboard / Jobs API and the jobs' drivers; no GPUs.
    resources: {"CPU": 8, "GPU": 0}
    node_config:
      InstanceType: m5.2xlarge          # 8 vCPU, 32 GiB
      # No ImageId: Ray picks the region's Deep Learning AMI (Ubuntu, NVIDIA driver).
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 200
    min_workers: 0
    max_workers: 0
  gpu4:
    # 4 GPUs of the 2080Ti class per node. The closest cloud instance is g4dn.12xlarge:
    # 4x T4 (Turing like the 2080Ti, 16 GB each, somewhat slower), 48 vCPU, 192 GiB.
    # One such node is the paper's set-up (batch 1 per GPU, 4 Ray Train workers).
    resources: {"CPU": 48, "GPU": 4}
    node_config:
      InstanceType: g4dn.12xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 300
    min_workers: 1
    max_workers: 2

head_node_type: head

# The repository, synced to every node (`ray up` runs from its root). Files that
# .gitignore lists (.venv, outputs, ...) stay here; a node builds its own environment.
file_mounts:
  "~/umvs": "."
rsync_filter:
  - ".gitignore"
rsync_exclude:
  - "**/.git"
  - "**/.git/**"
file_mounts_sync_continuously: false

initialization_commands: []

setup_commands:
  # EDIT the two values in this first command; they are the only cluster-specific ones:
  #   TORCH_INDEX_URL  the wheel index of the CUDA build of torch that matches the nodes'
  #                    NVIDIA driver (pytorch.org's install selector prints it). Empty: the
  #                    default index, whose Linux x86-64 wheels are CUDA builds.
  #   UMVS_SHARED      an NFS export ("server:/path") mounted at /shared on every node.
  #                    Empty: nothing is mounted; then `out` must be an object-store URI.
  - printf 'export TORCH_INDEX_URL=%s\nexport UMVS_SHARED=%s\n' '' '' > ~/.umvs_env
  # System packages the project's bootstrap needs (open3d's libusb, venv for python3).
  - sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 python3-venv nfs-common
  - . ~/.umvs_env && if [ -n "$UMVS_SHARED" ]; then sudo mkdir -p /shared && (mountpoint -q /shared || sudo mount -t nfs4 "$UMVS_SHARED" /shared) && sudo chown "$USER" /shared; fi
  # The project's own set-up: the .venv with torch (CUDA build), ray, mlflow, open3d, umvs.
  - . ~/.umvs_env && cd ~/umvs && bash scripts/bootstrap.sh
  # Jobs' drivers and Ray's workers run the .venv's python.
  - grep -q 'umvs/.venv/bin' ~/.bashrc || echo 'export PATH="$HOME/umvs/.venv/bin:$PATH"' >> ~/.bashrc

head_setup_commands: []
worker_setup_commands: []

# `ray stop` here is safe: a launcher node runs nothing but this cluster's Ray.
# The dashboard (Jobs API) binds the head's loopback only; reach it through
# `ray dashboard` (an SSH tunnel). The GCS port 6379 and the object manager port 8076
# are for the nodes of the cluster; keep them inside its security group.
#
# The MLflow tracking server starts on the head before Ray (cluster/tracking_server.py:
# `mlflow server` of the .venv, waited for until it answers), bound to the head's private
# address, port 5000: its SQLite store on the head's disk (~/umvs-tracking), artifacts on
# the shared storage (/shared/umvs/mlartifacts, or an object-store URI). Every node's Ray
# gets its URI as MLFLOW_TRACKING_URI, so every job and worker logs there. The server has
# no authentication: keep port 5000 inside the security group too; reach its UI through
# an SSH tunnel (ssh -L 5000:HEAD_PRIVATE_IP:5000 ubuntu@HEAD).
head_start_ray_commands:
  - export PATH="$HOME/umvs/.venv/bin:$PATH"; ray stop; python -m cluster.tracking_server stop --root ~/umvs-tracking
  - >-
    export PATH="$HOME/umvs/.venv/bin:$PATH"; ulimit -n 65536;
    MLFLOW_TRACKING_URI="$(python -m cluster.tracking_server start --root ~/umvs-tracking
    --artifact-root /shared/umvs/mlartifacts --host "$(hostname -I | cut -d' ' -f1)" --port 5000)" &&
    export MLFLOW_TRACKING_URI &&
    ray start --head --port=6379 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml
    --dashboard-host=127.0.0.1 --dashboard-port=8265
    --num-gpus=0 --disable-usage-stats

worker_start_ray_commands:
  - export PATH="$HOME/umvs/.venv/bin:$PATH"; ray stop
  - >-
    export PATH="$HOME/umvs/.venv/bin:$PATH"; ulimit -n 65536;
    export MLFLOW_TRACKING_URI="$(python -m cluster.tracking_server uri --host $RAY_HEAD_IP --port 5000)";
    ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
    --disable-usage-stats
