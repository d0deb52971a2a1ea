# zenrl on Kubernetes through KubeRay (docs/scale-out.md, "On a Ray cluster").
#
# A RayCluster whose head carries the `zenrl_head` resource, so that `zenrl up --ray` pins the
# zenoh router, the API, the learner and the evaluator to it, and a worker group for the actors.
# The image is zenrl's own with the Ray extra:
#   docker build --build-arg ZENRL_EXTRAS=ray -t zenrl-ray:latest .
# Then, from a shell in the head pod (kubectl exec -it <head pod> -- bash):
#   zenrl up --ray auto --actors 8
#   zenrl train experiments/cartpole/ppo.toml --ray
# Ray's own ports stay inside the cluster; the Service below exposes zenoh (7447: actors outside
# the cluster may join as compose actors do) and the API (8642).
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: zenrl
spec:
  rayVersion: "2.60.0"
  headGroupSpec:
    rayStartParams:
      resources: '"{\"zenrl_head\": 1}"'
      include-dashboard: "false"
    template:
      metadata:
        labels:
          app.kubernetes.io/name: zenrl
      spec:
        containers:
          - name: ray-head
            image: zenrl-ray:latest
            env:
              - name: ZENRL_VAR_DIR
                value: /app/var
            ports:
              - containerPort: 6379
                name: gcs
              - containerPort: 7447
                name: zenoh
              - containerPort: 8642
                name: api
            resources:
              requests: {cpu: "4", memory: 8Gi}
              limits: {cpu: "4", memory: 8Gi}
            volumeMounts:
              - name: var
                mountPath: /app/var
        volumes:
          - name: var
            emptyDir: {}  # the learner's checkpoints and the API's store: use a PVC to keep them
  workerGroupSpecs:
    - groupName: actors
      replicas: 2
      minReplicas: 1
      maxReplicas: 16
      rayStartParams: {}
      template:
        spec:
          containers:
            - name: ray-worker
              image: zenrl-ray:latest
              resources:
                requests: {cpu: "4", memory: 4Gi}
                limits: {cpu: "4", memory: 4Gi}
---
# The router and the API, reachable by name: zenrl-head.<namespace>.svc:7447 and :8642.
apiVersion: v1
kind: Service
metadata:
  name: zenrl-head
spec:
  selector:
    ray.io/cluster: zenrl
    ray.io/node-type: head
  ports:
    - name: zenoh
      port: 7447
      targetPort: 7447
    - name: api
      port: 8642
      targetPort: 8642
