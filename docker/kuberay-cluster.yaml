# KubeRay RayCluster for giga-orchestrate: one CPU head, GPU workers (one GPU per pod).
# Every pod mounts the same ReadWriteMany volume at /data: put the scene (COLMAP model +
# images) and the run folder there, and point the scene YAML at /data paths.
#
# Token auth (KubeRay >= 1.5.1, Ray >= 2.52): create the token Secret first, then apply:
#   kubectl create secret generic giga-ray-token --from-literal=auth_token="$(openssl rand -hex 32)"
# KubeRay sets RAY_AUTH_MODE=token and RAY_AUTH_TOKEN from it on every Ray container. The
# dashboard listens on 127.0.0.1 only; reach it with
#   kubectl port-forward pod/<head pod> 8265:8265
# and RAY_AUTH_TOKEN set to the same token where you run `giga-orchestrate submit`.
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: giga-data
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 500Gi
---
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: giga-orchestrate
spec:
  rayVersion: "2.60.0"
  authOptions:
    mode: token
    secretName: giga-ray-token      # data key auth_token
  headGroupSpec:
    rayStartParams:
      dashboard-host: "127.0.0.1"
      num-cpus: "0"
      num-gpus: "0"
    template:
      spec:
        # `ray job stop` and pod deletion send SIGTERM: the driver asks every block to checkpoint
        # (up to 60 s) before it exits, so both grace periods are longer than that
        terminationGracePeriodSeconds: 90
        containers:
          - name: ray-head
            image: ghcr.io/giga-orchestrate/giga-orchestrate:cuda
            command: ["/bin/bash", "-lc", "--"]
            args: ["ulimit -n 65536; echo head"]
            ports:
              - {containerPort: 6379, name: gcs}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              requests: {cpu: "4", memory: 16Gi}
              limits: {cpu: "4", memory: 16Gi}
            env:
              - {name: RAY_AUTH_MODE, value: token}
              - name: RAY_AUTH_TOKEN
                valueFrom: {secretKeyRef: {name: giga-ray-token, key: auth_token}}
              - {name: RAY_JOB_STOP_WAIT_TIME_S, value: "75"}   # Ray's default SIGKILLs a job 3 s after SIGTERM
            volumeMounts:
              - {name: data, mountPath: /data}
        volumes:
          - name: data
            persistentVolumeClaim: {claimName: giga-data}
  workerGroupSpecs:
    - groupName: gpu-workers
      replicas: 4
      minReplicas: 1
      maxReplicas: 16
      rayStartParams:
        num-gpus: "1"
        num-cpus: "8"
      template:
        spec:
          terminationGracePeriodSeconds: 90
          containers:
            - name: ray-worker
              image: ghcr.io/giga-orchestrate/giga-orchestrate:cuda
              resources:
                requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
                limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
              env:
                - {name: RAY_AUTH_MODE, value: token}
                - name: RAY_AUTH_TOKEN
                  valueFrom: {secretKeyRef: {name: giga-ray-token, key: auth_token}}
              volumeMounts:
                - {name: data, mountPath: /data}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: giga-data}
            - name: dshm
              emptyDir: {medium: Memory}
