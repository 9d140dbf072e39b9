{{/* The chart's name, truncated for Kubernetes names. */}}
{{- define "joyra.fullname" -}}
{{- printf "%s" .Release.Name | trunc 50 | trimSuffix "-" -}}
{{- end -}}

{{- define "joyra.labels" -}}
app.kubernetes.io/name: joyra
app.kubernetes.io/instance: {{ .Release.Name }}
app.kubernetes.io/version: {{ .Chart.AppVersion | quote }}
app.kubernetes.io/managed-by: {{ .Release.Service }}
helm.sh/chart: {{ printf "%s-%s" .Chart.Name .Chart.Version }}
{{- end -}}

{{- define "joyra.coordinatorEndpoint" -}}
{{- printf "tcp/%s-coordinator:%d" (include "joyra.fullname" .) (int .Values.coordinator.port) -}}
{{- end -}}

{{- define "joyra.dataVolume" -}}
- name: data
{{- if .Values.data.existingClaim }}
  persistentVolumeClaim:
    claimName: {{ .Values.data.existingClaim }}
{{- else }}
  emptyDir: {}
{{- end }}
{{- end -}}
