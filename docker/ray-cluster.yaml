# `ray up docker/ray-cluster.yaml` on plain VMs (on-premise provider): every VM runs the same
# image; /shared must be the same shared filesystem (NFS, Lustre, ...) on every VM.
# Token auth: put one token in /etc/giga/ray_token on every VM (readable by uid 1000 only), e.g.
#   openssl rand -hex 32 | sudo install -m 0400 -o 1000 /dev/stdin /etc/giga/ray_token
# Containers read it through RAY_AUTH_TOKEN_PATH. The dashboard listens on 127.0.0.1 only:
#   ssh -L 8265:127.0.0.1:8265 ubuntu@10.0.0.10   then   giga-orchestrate submit ... --address http://127.0.0.1:8265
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
    - -v /etc/giga/ray_token:/run/secrets/ray_token:ro
    - -e RAY_AUTH_TOKEN_PATH=/run/secrets/ray_token
    - -e RAY_JOB_STOP_WAIT_TIME_S=75    # `ray job stop`: time for the blocks to checkpoint (Ray's default: 3 s)
    - --shm-size=16g
head_start_ray_commands:
  - ray stop
  - ray start --head --port=6379 --dashboard-host=127.0.0.1 --dashboard-port=8265 --num-gpus=0 --autoscaling-config=~/ray_bootstrap_config.yaml
worker_start_ray_commands:
  - ray stop
  - ray start --address=$RAY_HEAD_IP:6379 --num-gpus=1
