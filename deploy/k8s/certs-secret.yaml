# Template of the Secret the secure profile mounts (deploy/k8s/secure). Easier:
#   kubectl create secret generic props-certs --from-file=DIR/ca.pem --from-file=DIR/router.pem ...
# (see deploy/k8s/secure/kustomization.yaml). To use this file instead, paste each PEM file made by
# deploy/certs/make-certs.sh under its key, indented, and `kubectl apply -f` it. Never put
# ca-key.pem here, and never commit a filled-in copy. With N worker identities (make-certs.sh
# --workers N, make-secure.py --workers N) the keys are worker-1.pem, worker-1-key.pem, ... in
# place of worker.pem and worker-key.pem; operator.pem is not needed in the cluster.
apiVersion: v1
kind: Secret
metadata:
  name: props-certs
  labels:
    app.kubernetes.io/part-of: props
type: Opaque
stringData:
  ca.pem: |
    -----BEGIN CERTIFICATE-----
    (contents of ca.pem)
    -----END CERTIFICATE-----
  router.pem: |
    -----BEGIN CERTIFICATE-----
    (contents of router.pem)
    -----END CERTIFICATE-----
  router-key.pem: |
    -----BEGIN PRIVATE KEY-----
    (contents of router-key.pem)
    -----END PRIVATE KEY-----
  coordinator.pem: |
    -----BEGIN CERTIFICATE-----
    (contents of coordinator.pem)
    -----END CERTIFICATE-----
  coordinator-key.pem: |
    -----BEGIN PRIVATE KEY-----
    (contents of coordinator-key.pem)
    -----END PRIVATE KEY-----
  worker.pem: |
    -----BEGIN CERTIFICATE-----
    (contents of worker.pem)
    -----END CERTIFICATE-----
  worker-key.pem: |
    -----BEGIN PRIVATE KEY-----
    (contents of worker-key.pem)
    -----END PRIVATE KEY-----
