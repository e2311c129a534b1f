# A component: the router runs `props-coord router` (a Zenoh router from the eclipse-zenoh Python
# package, coordinator/router.py) in the project's image instead of zenohd in eclipse/zenoh, with
# the same profile: router.json5, or router-secure.json5 in deploy/k8s/secure. Use it by
# uncommenting
#   components:
#     - ../python-router
# in deploy/k8s/base/kustomization.yaml (the base's image setting then applies to it; the secure
# overlay, built on the base, gets it too).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: router.yaml
