# The Ray auth token of the roilqr RayCluster / RayJob (RAY_AUTH_MODE=token).
#
# Do not commit a real token.  Create the Secret from a fresh random token instead:
#
#   kubectl create secret generic roilqr-ray-auth \
#       --from-literal=auth_token="$(openssl rand -hex 32)"
#
# (or: python -c 'import secrets; print(secrets.token_hex(32))'), or replace the
# placeholder below with such a token and `kubectl apply -f` this file -- then keep
# the edited copy out of git.  Rotating it: update the Secret, then recreate the
# cluster (every Ray pod reads the token at start).
#
# Clients (roilqr submit / ray job submit through `kubectl port-forward`) need the same token:
#
#   export RAY_AUTH_MODE=token
#   export RAY_AUTH_TOKEN="$(kubectl get secret roilqr-ray-auth -o jsonpath='{.data.auth_token}' | base64 -d)"
apiVersion: v1
kind: Secret
metadata:
  name: roilqr-ray-auth
  labels:
    app.kubernetes.io/name: roilqr
type: Opaque
stringData:
  auth_token: "REPLACE-ME-with-the-output-of-openssl-rand-hex-32"
