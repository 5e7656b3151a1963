"""Check Kubernetes manifests against the API's own schemas, offline.

Usage: python k8s_schema_check.py FILE...  (used by tests/sweep_kubernetes.rs)

Every document of every FILE is validated in strict mode (unknown fields
are errors) with the kubernetes-validate package against the schemas of
Kubernetes 1.29 (the first release with per-index retries on by default),
1.33 and the newest the package carries. On success the documents are
printed as JSON, so the caller reads what a YAML parser read. On the
first schema violation the error goes to stderr and the exit status is 3
(anything else that goes wrong exits 1, as Python does).
"""

import json
import sys

import kubernetes_validate
import yaml


def main(paths):
    versions = ["1.29.0", "1.33.0", kubernetes_validate.latest_version()]
    docs = []
    for path in paths:
        with open(path, encoding="utf-8") as f:
            for doc in yaml.safe_load_all(f):
                if doc is None:
                    continue
                for v in versions:
                    try:
                        kubernetes_validate.validate(doc, v, strict=True)
                    except kubernetes_validate.ValidationError as e:
                        print(f"{path}: Kubernetes {v}: {e}", file=sys.stderr)
                        return 3
                docs.append(doc)
    json.dump({"versions": versions, "documents": docs}, sys.stdout)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
