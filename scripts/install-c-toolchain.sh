#!/usr/bin/env bash
# The C toolchain of the ECU checks (make c-check, tests marked "ctoolchain"), from Debian's
# packages: clang, the ARM bare-metal cross compiler with newlib (Cortex-M4F / M7), QEMU for
# Cortex-M (instruction counts with -icount) and cppcheck (its MISRA C:2012 addon).
# Installs only what is missing; needs root (or sudo) and apt.
set -euo pipefail
need=()
command -v clang >/dev/null || need+=(clang)
command -v arm-none-eabi-gcc >/dev/null || need+=(gcc-arm-none-eabi)
[ -e /usr/lib/arm-none-eabi/newlib ] || [ -e /usr/lib/arm-none-eabi/lib ] || need+=(libnewlib-arm-none-eabi)
command -v qemu-system-arm >/dev/null || need+=(qemu-system-arm)
command -v cppcheck >/dev/null || need+=(cppcheck)
if [ ${#need[@]} -eq 0 ]; then
  echo "install-c-toolchain: clang, arm-none-eabi-gcc, qemu-system-arm and cppcheck are installed"
  exit 0
fi
sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"
echo "install-c-toolchain: installing ${need[*]}"
$sudo apt-get update -qq
DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${need[@]}"
