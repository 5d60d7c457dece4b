/* The prelude of every generated kernel (hocbf/fastpath/scalar.py: C_PRELUDE): the helpers the emitted
   expressions call, with torch's semantics (NaN propagates through max/min; remainder takes the divisor's sign). */
#include <math.h>
#include <stdint.h>
static inline double hocbf_rem(double a, double b) {
    double m = fmod(a, b);
    if (m != 0 && ((b < 0) != (m < 0))) m += b;
    return m;
}
static inline double hocbf_max(double a, double b) { return (a != a || a > b) ? a : b; }
static inline double hocbf_min(double a, double b) { return (a != a || a < b) ? a : b; }
static inline double hocbf_sign(double a) { return a != a ? a : (double)((a > 0) - (a < 0)); }
/* a solver a kernel may not call (the one-row closed form where one control is fused) is no warning */
#define HOCBF_UNUSED __attribute__((unused))
