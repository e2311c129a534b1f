# Optional: more workers while they are busy. A worker simulates at full CPU while it holds a
# lease and idles while the coordinator updates the policy, so CPU utilization is a fair signal.
# Needs the metrics server in the cluster; remove this file from kustomization.yaml to scale by hand.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: props-worker
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: props-worker
  minReplicas: 1
  maxReplicas: 32
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
