{{/* The release's name, truncated for Kubernetes names. */}}
{{- define "joyra.fullname" -}}
{{- printf "%s" .Release.Name | trunc 50 | trimSuffix "-" -}}
{{- end -}}

{{/* Labels every object carries. */}}
{{- define "joyra.labels" -}}
app.kubernetes.io/name: joyra
app.kubernetes.io/instance: {{ .Release.Name }}
app.kubernetes.io/version: {{ .Chart.AppVersion | quote }}
app.kubernetes.io/managed-by: {{ .Release.Service }}
helm.sh/chart: {{ printf "%s-%s" .Chart.Name .Chart.Version }}
{{- end -}}

{{/* The image every container runs. */}}
{{- define "joyra.image" -}}
image: "{{ .Values.image.repository }}:{{ .Values.image.tag }}"
imagePullPolicy: {{ .Values.image.pullPolicy }}
{{- end -}}

{{/* The job's world size W: worker pods × ranks per pod; a power of two, or rendering fails. */}}
{{- define "joyra.worldSize" -}}
{{- $w := mul (int .Values.worker.pods) (int .Values.worker.ranksPerPod) -}}
{{- if not (has (int $w) (list 1 2 4 8 16 32 64 128 256 512 1024 2048 4096)) -}}
{{- fail (printf "worker.pods (%d) × worker.ranksPerPod (%d) = %d workers: the job's workers.count must be a power of two" (int .Values.worker.pods) (int .Values.worker.ranksPerPod) $w) -}}
{{- end -}}
{{- $w -}}
{{- end -}}

{{/* tls or tcp: the zenoh link protocol of every endpoint. */}}
{{- define "joyra.proto" -}}
{{- if .Values.tls.enabled }}tls{{ else }}tcp{{ end -}}
{{- end -}}

{{/* The coordinator's endpoint, through its Service. */}}
{{- define "joyra.coordinatorEndpoint" -}}
{{- printf "%s/%s-coordinator:%d" (include "joyra.proto" .) (include "joyra.fullname" .) (int .Values.coordinator.port) -}}
{{- end -}}

{{/* The shared claim's name (data, runs, checkpoints). */}}
{{- define "joyra.claimName" -}}
{{- .Values.data.existingClaim | default (printf "%s-data" (include "joyra.fullname" .)) -}}
{{- end -}}

{{/* Volumes every pod has: the shared claim, a writable /tmp, and the TLS Secret. */}}
{{- define "joyra.commonVolumes" -}}
- name: data
  persistentVolumeClaim:
    claimName: {{ include "joyra.claimName" . }}
- name: tmp
  emptyDir:
    sizeLimit: {{ .Values.tmpSizeLimit }}
{{- if .Values.tls.enabled }}
- name: tls
  secret:
    secretName: {{ .Values.tls.secretName }}
    defaultMode: 0440
{{- end }}
{{- end -}}

{{/* The mounts of the common volumes. */}}
{{- define "joyra.commonMounts" -}}
- name: data
  mountPath: /data
- name: tmp
  mountPath: /tmp
{{- if .Values.tls.enabled }}
- name: tls
  mountPath: {{ .Values.tls.mountPath }}
  readOnly: true
{{- end }}
{{- end -}}

{{/* The pod-level security context. */}}
{{- define "joyra.podSecurityContext" -}}
{{- toYaml .Values.podSecurityContext }}
{{- end -}}

{{/* The container-level security context. */}}
{{- define "joyra.securityContext" -}}
{{- toYaml .Values.securityContext }}
{{- end -}}
