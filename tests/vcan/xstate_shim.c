/*
 * LD_PRELOAD shim for Debian's User-Mode Linux 6.1 (linux.uml) on hosts with a large XSAVE area.
 *
 * UML saves and restores each guest process's FPU/vector registers with
 * ptrace(PTRACE_GETREGSET / PTRACE_SETREGSET, NT_X86_XSTATE) on a buffer of a size fixed when it
 * was built (2696 bytes in 6.1um: x87/SSE + AVX + AVX-512 + PKRU). The host kernel accepts a
 * SETREGSET only with exactly its own XSAVE size, which is larger on CPUs with AMX (10688 bytes
 * on the Xeons this project runs on) and smaller on CPUs without AVX-512. There every restore
 * fails with EFAULT and the guest's init dies at once:
 *     userspace - ptrace set fp regs failed, errno = 14
 *     Kernel panic - not syncing: Attempted to kill init! exitcode=0x0000000b
 * (Fixed upstream in 6.13, "um: switch to regset API and depend on XSTATE"; Debian 12 ships 6.1.)
 *
 * Forcing UML onto its fxsave fallback is not an option: it then loses the AVX/AVX-512 state of
 * every guest process at every trap, and glibc's AVX2/EVEX string functions break (printf stops
 * expanding "%s", insmod fails with "Invalid parameters", Python segfaults) - seen here.
 *
 * So this shim keeps UML on the XSTATE path and fixes only the size: a SETREGSET of a size the
 * host refuses becomes a SETREGSET of the host's size, UML's bytes first and zeros after them.
 * Everything UML knows about (x87, SSE, AVX, AVX-512, and the XSAVE header that says which
 * components are in use) is restored exactly. Components past UML's buffer are AMX tile data,
 * which no guest process can use (it needs a permission UML does not grant), so the header marks
 * them unused and the kernel puts them in their initial state whatever the zeros say. GETREGSET
 * needs nothing: the kernel truncates it to the caller's buffer. The host's size is learnt once,
 * from one GETREGSET with a large buffer. Every other ptrace request goes straight to glibc's;
 * when the sizes match, nothing changes. (Reading the whole area before each write instead
 * doubled the cost of every guest system call here: 7 us -> 17 us.)
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <elf.h>
#include <stdarg.h>
#include <string.h>
#include <sys/types.h>
#include <sys/uio.h>

#define PTRACE_GETREGSET 0x4204
#define PTRACE_SETREGSET 0x4205

typedef long (*ptrace_fn)(int, pid_t, void *, void *);

static ptrace_fn real_ptrace;
/* UML's tracer runs on one host thread (one UML CPU), so one static buffer suffices. */
static size_t host_size;
static unsigned char whole[64 * 1024] __attribute__((aligned(64)));

long ptrace(int request, ...)
{
    va_list ap;
    va_start(ap, request);
    pid_t pid = va_arg(ap, pid_t);
    void *addr = va_arg(ap, void *);
    void *data = va_arg(ap, void *);
    va_end(ap);

    if (!real_ptrace)
        real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
    if (request == PTRACE_SETREGSET && (long)addr == NT_X86_XSTATE && data != NULL) {
        struct iovec *theirs = data;
        if (!host_size) {
            struct iovec probe = { whole, sizeof whole };
            long r = real_ptrace(PTRACE_GETREGSET, pid, addr, &probe);
            if (r < 0)
                return r;
            host_size = probe.iov_len;
            memset(whole, 0, sizeof whole);
        }
        if (theirs->iov_len != host_size) {
            size_t n = theirs->iov_len < host_size ? theirs->iov_len : host_size;
            struct iovec mine = { whole, host_size };
            memcpy(whole, theirs->iov_base, n);
            return real_ptrace(PTRACE_SETREGSET, pid, addr, &mine);
        }
    }
    return real_ptrace(request, pid, addr, data);
}
