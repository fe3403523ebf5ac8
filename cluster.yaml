# Ray cluster launcher config for DistillFlow: one CPU head (driver) and GPU workers (teachers, labelling tasks,
# student). Start it with `ray up cluster.yaml`, forward the dashboard port over SSH, and submit the job:
#   ray dashboard cluster.yaml            # keeps running: forwards the head's 127.0.0.1:8265 to this machine's
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- distillflow run --preset paper --run-dir s3://bucket/run
# The paper run with 2 teachers of 4 GPUs each at once and a 4-GPU student (Ray Train DDP, README "On a Ray cluster"):
#   ray job submit --address http://127.0.0.1:8265 --working-dir . -- distillflow run --preset paper \
#       --run-dir s3://bucket/run --set teacher.workers=4 --set student.workers=4
# needs 8 GPUs: the two 4-GPU g5.12xlarge workers below (each teacher's 4 workers fit on one node; NCCL also spans
# nodes when they do not).
# The dashboard and its job API run any code submitted to them, so the head binds them to loopback only
# (--dashboard-host=127.0.0.1): only someone who can SSH into the head reaches them. Keep Ray's token
# authentication on (RAY_AUTH_MODE=token where you submit; never set it to disabled), and open no port of the
# head's security group beyond SSH.
cluster_name: distillflow

max_workers: 2
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-west-2
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    resources: {"CPU": 8}
    node_config:
      InstanceType: m5.2xlarge
      ImageId: latest_dlami  # Ray resolves the region's newest AWS Deep Learning AMI (CUDA drivers)
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}
  gpu_worker:
    min_workers: 0
    max_workers: 2
    resources: {"CPU": 48, "GPU": 4}
    node_config:
      InstanceType: g5.12xlarge  # 4 × A10G (24 GiB each), 48 vCPUs, 192 GiB
      ImageId: latest_dlami
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200}

head_node_type: head

file_mounts:
  /home/ubuntu/distillflow: .

# Install this project (its CUDA torch from PyPI on the GPU image) on every node.
setup_commands:
  - python3 -m pip install -U pip
  - python3 -m pip install -e /home/ubuntu/distillflow

head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=127.0.0.1 --autoscaling-config=~/ray_bootstrap_config.yaml

worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379
