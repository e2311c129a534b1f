# PROPS on Kubernetes, secure profile: mutual TLS between every pod and the router, and the
# router's access control by certificate name (deploy/zenoh/router-secure.json5).
#
# First make the certificates and store them in the Secret props-certs (never the CA key):
#   deploy/certs/make-certs.sh ./props-certs
#   kubectl create secret generic props-certs \
#     --from-file=./props-certs/ca.pem \
#     --from-file=./props-certs/router.pem --from-file=./props-certs/router-key.pem \
#     --from-file=./props-certs/coordinator.pem --from-file=./props-certs/coordinator-key.pem \
#     --from-file=./props-certs/worker.pem --from-file=./props-certs/worker-key.pem
# (or fill in deploy/k8s/certs-secret.yaml), then:
#   kubectl apply -k deploy/k8s/secure
# Each pod mounts only its own key: the router's, the coordinator's, or the workers'.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../base
patches:
  - path: router.yaml
  - path: coordinator.yaml
  - path: worker.yaml
