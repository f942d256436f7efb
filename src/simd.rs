//! Run-time CPU feature dispatch for the crate's own loops (faer does its own).

/// Defines `fn NAME(args)` that runs `IMPL(args)` compiled for AVX2+FMA when the CPU has them,
/// and the baseline build otherwise. `IMPL` should be `#[inline(always)]` so that it is compiled
/// into each copy. A leading `pub` makes the function public.
#[macro_export]
#[doc(hidden)]
macro_rules! simd_dispatch {
    ($(#[$doc:meta])* pub fn $name:ident($($arg:ident: $ty:ty),*) => $imp:ident) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) {
            $crate::simd_dispatch!(@body $imp($($arg: $ty),*))
        }
    };
    ($(#[$doc:meta])* fn $name:ident($($arg:ident: $ty:ty),*) => $imp:ident) => {
        $(#[$doc])*
        fn $name($($arg: $ty),*) {
            $crate::simd_dispatch!(@body $imp($($arg: $ty),*))
        }
    };
    (@body $imp:ident($($arg:ident: $ty:ty),*)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2($($arg: $ty),*) {
                $imp($($arg),*)
            }
            if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU supports the features this copy was compiled for.
                return unsafe { avx2($($arg),*) };
            }
        }
        $imp($($arg),*)
    }};
}
