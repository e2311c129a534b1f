# PROPS on Kubernetes, plain profile (no TLS: a trusted cluster network only).
#   kubectl apply -k deploy/k8s/base          (secure profile: deploy/k8s/secure)
# Point the image at your registry first (the image of deploy/container/Containerfile):
#   cd deploy/k8s/base && kubectl kustomize edit ... or edit `images:` below.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: props
resources:
  - zenoh-config.yaml
  - router.yaml
  - coordinator.yaml
  - worker.yaml
  - worker-hpa.yaml
# Without the zenohd image (the router as `props-coord router` in the project's image), uncomment:
# components:
#   - ../python-router
# Keep the image in step with deploy/k8s/secure/kustomization.yaml's.
images:
  - name: props-worker
    newName: props-worker  # e.g. registry.example.org/props-worker
    newTag: "0.1.0"
