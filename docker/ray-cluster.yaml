# `ray up docker/ray-cluster.yaml` on plain VMs (on-premise provider): every VM runs the same
# image; /shared must be the same shared filesystem (NFS, Lustre, ...) on every VM.
cluster_name: giga-orchestrate
max_workers: 8
upscaling_speed: 1.0
provider:
  type: local
  head_ip: 10.0.0.10
  worker_ips: [10.0.0.11, 10.0.0.12, 10.0.0.13, 10.0.0.14]
auth:
  ssh_user: ubuntu
  ssh_private_key: ~/.ssh/id_ed25519
docker:
  image: ghcr.io/giga-orchestrate/giga-orchestrate:cuda
  container_name: giga
  pull_before_run: true
  run_options:
    - --gpus all
    - --ulimit nofile=65536:65536
    - -v /shared:/shared
    - -e RAY_AUTH_MODE=token
    - --shm-size=16g
head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=0.0.0.0 --dashboard-port=8265 --num-gpus=0 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379 --num-gpus=1
