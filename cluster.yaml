# Ray cluster launcher config for qgmg dataset generation (AWS).
#
#   ray up cluster.yaml                      # start (or update) the cluster
#   ray dashboard cluster.yaml               # forward the dashboard to localhost:8265 over SSH
#   RAY_ADDRESS=http://127.0.0.1:8265 ray job submit --working-dir . -- \
#       python jobs/generate.py --preset paper --out s3://BUCKET/runs/paper-1
#   ray down cluster.yaml
#
# Outputs must go to shared or object storage (s3://..., or the EFS mount below), never to a
# node-local path: workers on different nodes write the shards of one run.
#
# Security (docs/cluster.md): the job server runs any code it is sent, so it
# listens on the head's loopback only and is reached through `ray dashboard`'s SSH tunnel; every
# Ray connection needs the cluster's auth token, which `ray up` copies from this machine
# (RAY_AUTH_TOKEN_PATH, else ~/.ray/auth_token); and the nodes sit in one security group of
# yours that admits SSH from your address range and traffic between its members, nothing else.
cluster_name: qgmg

# Token authentication on every node (Ray's default, stated so it is not switched off by a
# machine's RAY_AUTH_MODE).
auth_mode: token

# Worker nodes in addition to the head.
max_workers: 32
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

# Every node type names the same security group (created once, docs/cluster.md):
# inbound SSH (tcp/22) from your CIDR, and all traffic from members of the group itself. Without
# SecurityGroupIds the launcher makes its own group, which admits SSH from anywhere (0.0.0.0/0).
available_node_types:
  # The head schedules and runs the driver only: CPU 0 keeps work on the workers.
  head:
    resources: {"CPU": 0}
    node_config:
      InstanceType: m6i.xlarge
      ImageId: ami-0dd6adfad4ad37eec  # Deep Learning AMI (Ubuntu 22.04); pick your region's
      SecurityGroupIds: &cluster_security_group [sg-REPLACE-WITH-YOUR-qgmg-cluster-GROUP]
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs:
            VolumeSize: 200
  # CPU workers: Taichi simulation, query sampling, stage 1 on CPU.
  cpu_worker:
    min_workers: 0
    max_workers: 24
    resources: {}
    node_config:
      InstanceType: c6i.8xlarge
      ImageId: ami-0dd6adfad4ad37eec
      SecurityGroupIds: *cluster_security_group
      InstanceMarketOptions:
        MarketType: spot
  # GPU workers: GNN rollouts of stage 1 / stage 2 / evaluation at the paper's sizes, trainers.
  gpu_worker:
    min_workers: 0
    max_workers: 8
    resources: {}
    node_config:
      InstanceType: g5.2xlarge
      ImageId: ami-0dd6adfad4ad37eec
      SecurityGroupIds: *cluster_security_group

head_node_type: head

# The package is installed from the copied checkout; `ray job submit --working-dir .` ships the
# code again per job, so a job always runs the code it was submitted with.
file_mounts:
  "/home/ubuntu/qgmg": "."

cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude:
  - "**/.git"
  - "**/.venv"
  - "**/runs"
rsync_filter:
  - ".gitignore"

initialization_commands: []

# Install qgmg at the cluster's Ray version: the Ray already on the image stays, so every node
# runs one Ray version (a mismatch between nodes fails at connect time).
setup_commands:
  - pip install -q "ray[default]==$(python -c 'import ray; print(ray.__version__)')"
  - pip install -q torch==2.13.0
  - pip install -q -e /home/ubuntu/qgmg
  - pip install -q boto3 s3fs

head_setup_commands: []
worker_setup_commands: []

# The dashboard (and its job-submission API) on the head's loopback: `ray dashboard` tunnels to it.
head_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --head --port=6379 --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=127.0.0.1

worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
