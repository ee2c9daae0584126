#!/usr/bin/env bash
# Prove the control core has no floating point: build it for Cortex-M4 and look for FP calls/instructions.
#
# Usage: tools/check_nofloat.sh [source files...]   (default: firmware/core/*.c)
# 1. soft-float build (-mfloat-abi=soft): any float/double arithmetic becomes a libgcc call
#    (__aeabi_fadd, __aeabi_d2iz, __addsf3 ...), so the objects must reference none of them;
# 2. hard-float build (-mfloat-abi=hard -mfpu=fpv4-sp-d16): the disassembly must contain no VFP
#    arithmetic, conversion or compare (vadd, vmul, vdiv, vcvt, vcmp, vsqrt, vfma ...). Plain data moves
#    (vldr/vstr/vmov of d registers) are allowed: GCC uses them to copy 64-bit integers; they are not
#    floating point, though they do need the FPU enabled (CPACR) in a hard-float image.
# Exit 0 when clean; 1 with the offending symbols/instructions listed.
set -euo pipefail
cd "$(dirname "$0")/.."

cc=${ARM_CC:-arm-none-eabi-gcc}
objdump=${ARM_OBJDUMP:-arm-none-eabi-objdump}
nm=${ARM_NM:-arm-none-eabi-nm}
for t in "$cc" "$objdump" "$nm"; do
    command -v "$t" >/dev/null || { echo "check_nofloat: $t not found (install gcc-arm-none-eabi)" >&2; exit 2; }
done

if [ $# -gt 0 ]; then srcs=("$@"); else srcs=(firmware/core/*.c); fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

flags=(-std=c11 -mcpu=cortex-m4 -mthumb -O2 -ffreestanding -Wall -Wextra -Werror -Wshadow -Wconversion -Ifirmware/core -Ifirmware)
status=0
for src in "${srcs[@]}"; do
    base=$(basename "$src" .c)
    "$cc" "${flags[@]}" -mfloat-abi=soft -c "$src" -o "$tmp/$base.soft.o"
    "$cc" "${flags[@]}" -mfloat-abi=hard -mfpu=fpv4-sp-d16 -c "$src" -o "$tmp/$base.hard.o"
    calls=$("$nm" -u "$tmp/$base.soft.o" | grep -E '__aeabi_(f|d|[ilu]*2[fd])|__(add|sub|mul|div|neg|cmp|eq|ne|lt|le|gt|ge|un|fix|float|extend|trunc)[a-z]*[sd]f' || true)
    insns=$("$objdump" -d "$tmp/$base.hard.o" | grep -E '\s(vadd|vsub|vmul|vnmul|vdiv|vneg|vabs|vsqrt|vcvt[a-z]*|vcmpe?|vfm[as]|vfnm[as]|vml[as]|vnml[as]|vmrs|vrint[a-z]*|vsel[a-z]*|vmaxnm|vminnm)(\.[a-z0-9.]+)?\s' || true)
    if [ -n "$calls" ]; then echo "check_nofloat: $src calls soft-float helpers:"; echo "$calls"; status=1; fi
    if [ -n "$insns" ]; then echo "check_nofloat: $src contains FPU instructions:"; echo "$insns"; status=1; fi
done
if [ $status -eq 0 ]; then echo "check_nofloat: ${#srcs[@]} files, no floating point"; fi
exit $status
