# PROPS on Kubernetes, secure profile: mutual TLS between every pod and the router, and the
# router's access control by certificate name (deploy/zenoh/router-secure.json5), which binds each
# worker id to its certificate.
#
# The worker identities: deploy/ ships one (CN "worker", one pod). For N worker pods, write the
# router's rules and the worker Deployments for CNs worker-1 .. worker-N, and make their
# certificates:
#   python deploy/make-secure.py --workers N && python deploy/k8s/make-configmap.py
#   deploy/certs/make-certs.sh --workers N ./props-certs
# Then store the certificates in the Secret props-certs (never the CA key):
#   kubectl create secret generic props-certs \
#     --from-file=./props-certs/ca.pem \
#     --from-file=./props-certs/router.pem --from-file=./props-certs/router-key.pem \
#     --from-file=./props-certs/coordinator.pem --from-file=./props-certs/coordinator-key.pem \
#     --from-file=./props-certs/worker.pem --from-file=./props-certs/worker-key.pem
# (for N workers: --from-file=./props-certs/worker-1.pem --from-file=./props-certs/worker-1-key.pem ...
# instead of worker.pem; or fill in deploy/k8s/certs-secret.yaml), then:
#   kubectl apply -k deploy/k8s/secure
# Each pod mounts only its own key: the router's, the coordinator's, or its worker identity's.
# Without the zenohd image: add `components: [../python-router]` to ../base/kustomization.yaml.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
  - workers.yaml
patches:
  - path: router.yaml
  - path: coordinator.yaml
  - path: no-shared-worker.yaml
  - path: no-worker-hpa.yaml
# The worker Deployments above are this overlay's own: they need the image set here too (the same
# as in ../base/kustomization.yaml).
images:
  - name: props-worker
    newName: props-worker  # e.g. registry.example.org/props-worker
    newTag: "0.1.0"
