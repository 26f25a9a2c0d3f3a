# The shared data root (raw recordings, manifests, out/, models/) for every KneeNav pod.
# ReadWriteMany: steps of one session run in different pods, possibly on different nodes.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: kneenav-data
spec:
  accessModes: [ReadWriteMany]
  storageClassName: nfs-client        # any RWX class: NFS, CephFS, Azure Files, EFS, Filestore
  resources:
    requests:
      storage: 2Ti                    # ~1 GB per 10-minute full-size session (README sizing)
