# Example Ray cluster for `ray up docs/cluster.yaml` (AWS; adapt provider/node types to yours).
# Every node runs the project's image (Dockerfile) and mounts the same shared storage at /data.
# Token authentication on every node: `ray up` copies this machine's token (~/.ray/auth_token,
# or the file RAY_AUTH_TOKEN_PATH names; `ray get-auth-token --generate` makes one) to the head,
# which gives it to the workers it launches. The token never goes into this file or the image.
cluster_name: datagen
max_workers: 16
upscaling_speed: 1.0
auth_mode: token                   # RAY_AUTH_MODE=token in every node's start commands
docker:
  image: datagen:latest            # docker build -t datagen:latest . (push to your registry)
  container_name: datagen
  run_options: ["--ulimit nofile=65536:65536", "-v /mnt/shared:/data"]
provider:
  type: aws
  region: us-west-2
  # Keep the cluster's ports private: a security group open only to the nodes themselves
  # (and SSH). Reach the dashboard/job API with `ray dashboard docs/cluster.yaml` (an SSH tunnel).
available_node_types:
  head:
    resources: {}
    node_config: {InstanceType: m6i.2xlarge}
  cpu_worker:                      # meshes, analyze, label, scenes (CPU units)
    min_workers: 0
    max_workers: 16
    resources: {}
    node_config: {InstanceType: c6i.8xlarge}
  gpu_worker:                      # train, and scenes with GPU fusion/rendering
    min_workers: 0
    max_workers: 2
    resources: {}
    node_config: {InstanceType: g5.2xlarge}
head_node_type: head
setup_commands: []
# The image's python is the project's environment, so job entrypoints (`python -m datagen`) run
# with it. The dashboard stays on the head's loopback (Ray's default host), never 0.0.0.0.
head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=127.0.0.1
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379
