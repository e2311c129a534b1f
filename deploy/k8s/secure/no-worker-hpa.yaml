# The base's autoscaler of the shared worker Deployment, which the secure profile has not
# (no-shared-worker.yaml): scale the secure profile by adding worker identities (make-secure.py).
$patch: delete
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: props-worker
