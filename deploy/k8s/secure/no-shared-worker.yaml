# The secure profile has one Deployment per worker identity (workers.yaml, written by
# deploy/make-secure.py): the base's shared worker Deployment goes (its pods would share one
# identity, and so one set of worker ids), and with it its autoscaler (no-worker-hpa.yaml).
$patch: delete
apiVersion: apps/v1
kind: Deployment
metadata:
  name: props-worker
