# KubeRay RayCluster for giga-orchestrate: one CPU head, GPU workers (one GPU per pod).
# Every pod mounts the same ReadWriteMany volume at /data: put the scene (COLMAP model +
# images) and the run folder there, and point the scene YAML at /data paths.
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
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"
      num-gpus: "0"
    template:
      spec:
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
          containers:
            - name: ray-worker
              image: ghcr.io/giga-orchestrate/giga-orchestrate:cuda
              resources:
                requests: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
                limits: {cpu: "8", memory: 48Gi, nvidia.com/gpu: 1}
              env:
                - {name: RAY_AUTH_MODE, value: token}
              volumeMounts:
                - {name: data, mountPath: /data}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: data
              persistentVolumeClaim: {claimName: giga-data}
            - name: dshm
              emptyDir: {medium: Memory}
